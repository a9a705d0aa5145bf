# uavbridge — set-up, main job and tests. Everything installs into ./.venv.
#   make fly    set up, then fly the built-in scenario (the README's first command)
#   make test   set up, then run the whole test suite (the README's second command; CI runs it)
# TORCH_SPEC picks the torch to install when the venv has none; on our build machines the
# local CPU wheel torch==2.13.0. Bring your own: make TORCH_SPEC='torch' or preinstall it.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0
PYTEST_ARGS ?=

.PHONY: setup fly test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install "$(TORCH_SPEC)"
	$(PY) -m pip install -e ".[dev]"
	touch $@

fly: setup
	$(VENV)/bin/uavbridge fly --sitl

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

bench: setup
	$(VENV)/bin/uavbridge bench models

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
