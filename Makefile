# uavbridge — set-up, main job and tests. Everything installs into ./.venv.
#   make fly    set up (the package and its runtime dependencies only), then fly the built-in
#               scenario (the README's first command)
#   make test   set up for testing (plus the dev extras and the C++ toolchain deploy/cpp's
#               tests build with), then run the whole test suite (the README's second command;
#               CI runs it)
# Each set-up step is a stamp file in the venv: it reruns only when pyproject.toml changes.
# TORCH_SPEC picks the torch to install when the venv has none; on our build machines the
# local CPU wheel torch==2.13.0. Bring your own: make TORCH_SPEC='torch' or preinstall it.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0
PYTEST_ARGS ?=
# three pytest-xdist workers on the 2-core box (a dev extra; the third fills the cores the real-time
# soak and the waiting flight tests leave idle: docs/performance.md, "Test suite wall time");
# tests that share a fixed port or a session build are pinned to one worker by xdist_group marks (--dist loadgroup). PYTEST_XDIST= runs serially.
# Where the wall time goes, per worker: make test PYTEST_ARGS='-p suite_timing' (tests/suite_timing.py).
PYTEST_XDIST ?= -n 3 --dist loadgroup

.PHONY: setup setup-test cpp-toolchain fly test bench clean

# what flying needs: the package (+ torch); no dev extras (MAVProxy alone pulls VTK + OpenCV)
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install "$(TORCH_SPEC)"
	$(PY) -m pip install -e .
	touch $@

# what the tests need on top: the dev extras, and cmake + a C++ compiler (the deploy/cpp
# tests fail without them rather than skip)
setup-test: $(VENV)/.installed-test cpp-toolchain

$(VENV)/.installed-test: $(VENV)/.installed pyproject.toml
	$(PY) -m pip install -e ".[dev]"
	touch $@

# idempotent (a check, not a stamp: it must notice a toolchain removed since); needs root or sudo
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
cpp-toolchain:
	command -v cmake >/dev/null && { command -v c++ || command -v g++; } >/dev/null || \
	  { $(SUDO) apt-get update && $(SUDO) apt-get install -y cmake g++; }

fly: setup
	$(VENV)/bin/uavbridge fly --sitl

test: setup-test
	$(PY) -m pytest $(PYTEST_XDIST) $(PYTEST_ARGS)

# exports and times the ONNX artefact too: needs the onnx packages of the dev extras
bench: setup-test
	$(VENV)/bin/uavbridge bench models

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
