"""The one conftest of the tests: every shared fixture lives here.

Layout: ``tests/unit/<package path>/test_<module>.py`` (one module of the source each, no
sockets, no subprocesses), ``tests/integration/`` (loopback sockets, Zenoh sessions, a SITL
in-process, third-party MAVLink clients, fuzzing) and ``tests/e2e/`` (whole
``uavbridge fly`` / ``agent`` / ``bench`` runs and other subprocesses).

The helper modules sit next to this file (``fakes``, ``sitl_helpers``, ``mav_helpers``,
``zenoh_helpers``, ``logs_helpers``, ``matrix_helpers``, ``unit_worlds``) and are imported
by their plain names: pyproject's ``pythonpath = ["tests"]`` puts this folder on sys.path
(the test modules themselves are imported with ``--import-mode=importlib``, so equal
basenames in different folders do not clash). Free ports come from the source's one helper,
:mod:`uavbridge.mavlink.ports`."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from deploy.artifact import ONNX_NAME, TS_NAME, LayoutInfo, current_layout, default_version
from deploy.export import export_policy
from policies.checkpoint import save_policy
from policies.networks import LeaderPolicy
from sim_sitl.config import SitlConfig
from sim_sitl.server import SitlServer
from uavbridge.config import DEFAULT, Config
from uavbridge.mavlink.ports import free_port_plan
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.scenario import Scenario, builtin, generate

from fakes import FakeSitl
from sitl_helpers import open_scenario
from unit_worlds import make_world

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "policies" / "shipped" / "leader.pt"
CPP_SRC = REPO / "deploy" / "cpp"


# ------------------------------------------------------------------- order
#: long tests that spend most of their wall time off a CPU (the 2-minute real-time soak:
#: ~20 s of CPU in ~130 s): collected first, so that with xdist they run beside the
#: CPU-bound flights rather than last, with the other worker out of work (pytest-xdist hands
#: out its units in collection order, the xdist_group ones before the rest)
RUN_FIRST = ("tests/e2e/test_soak.py::test_two_minute_soak",)


def pytest_collection_modifyitems(items):
    first = [it for it in items if it.nodeid in RUN_FIRST]
    items[:] = first + [it for it in items if it.nodeid not in RUN_FIRST]


# ------------------------------------------------------------------- every test
@pytest.fixture(autouse=True)
def one_torch_thread():
    """The machine is shared: multi-threaded torch on small nets only contends."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------- configuration
@pytest.fixture
def cfg() -> Config:
    return DEFAULT


@pytest.fixture
def few_scenarios():
    return generate("train", 4, 11) + [builtin("symmetric-trap")]


@pytest.fixture
def world_of():
    """Factory: world_of([("circle", (x, y), r), ("square", (x, y), half_side)])."""
    return make_world


# ------------------------------------------------------------------- Zenoh bus
@pytest.fixture
def bus_config(request) -> BusConfig:
    return BusConfig(swarm=f"t{abs(hash(request.node.nodeid)) % 10**8}")


@pytest.fixture
async def bus(bus_config):
    async with Bus(bus_config) as b:
        yield b


# ------------------------------------------------------------------- fake SITL
@pytest.fixture
def fake_sitl():
    """Factory: make(scenario, cfg) -> FakeSitl whose run task is cancelled at teardown."""
    tasks = []

    def make(sc: Scenario, cfg: Config, formation: bool = True) -> FakeSitl:
        sitl = FakeSitl(sc, cfg, formation)
        tasks.append(asyncio.get_running_loop().create_task(sitl.run()))
        return sitl

    yield make
    for t in tasks:
        t.cancel()


# ------------------------------------------------------------------- real SITL
@pytest.fixture
async def sitl_factory():
    """``await make(n=1, **SitlConfig kwargs, scenario=...) -> SitlServer`` (on a free port
    plan of its personality: never the stacks' fixed ports)."""
    servers: list[SitlServer] = []

    async def make(n: int = 1, scenario: Scenario | None = None, **kw) -> SitlServer:
        kw = {**free_port_plan(kw.get("autopilot", "px4"), n).bases(), **kw}
        cfg = SitlConfig(n_vehicles=n, **kw)
        srv = SitlServer(cfg, scenario or open_scenario())
        await srv.start()
        servers.append(srv)
        return srv

    yield make
    for s in reversed(servers):
        await s.close()


@pytest.fixture
def sitl_process(tmp_path):
    """``start(*cli_args) -> (Popen, ports dict)``: the real `python -m sim_sitl` entry
    point in a subprocess; terminated (then killed) at teardown."""
    procs: list[subprocess.Popen] = []

    def start(*args: str, timeout_s: float = 300.0):
        ports_file = tmp_path / f"ports{len(procs)}.json"
        with open(tmp_path / f"sitl{len(procs)}.log", "wb") as log:
            p = subprocess.Popen([sys.executable, "-m", "sim_sitl", "--ports-file", str(ports_file), *args],
                                 stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        # the SITL writes the file (not atomically) once it listens: wait until it parses
        # (``timeout_s`` only bounds a hang; an exited SITL fails at once)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return p, json.loads(ports_file.read_text())
            except (OSError, ValueError):
                pass
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"SITL did not start: {(tmp_path / f'sitl{len(procs) - 1}.log').read_text()}")
            time.sleep(0.05)

    yield start
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


# ------------------------------------------------------------------- the reference flight
@pytest.fixture(scope="session")
def several_flight(tmp_path_factory):
    """The flight `uavbridge fly --sitl -s several` flies (lockstep, the flight's default
    controller, one shared origin and clock, agents in one process), flown once per session
    as the fault matrix's baseline row (``none``): (RowResult, summary, {uav: agent_<i>.json}).
    Read-only. Lockstep makes it bit-reproducible, so every test that needs this reference
    shares it: the matrix baseline, the `fly --connect --lockstep` comparison, the
    realistic-frames comparison and the quiet half of the under-load test."""
    from matrix_helpers import fly_row

    return fly_row("none", tmp_path_factory.mktemp("several-flight"))


# ------------------------------------------------------------------- deploy
# Checkpoints built under tmp_path (never the shipped file), one export per session, and
# the C++ program built once per session.
def make_policy(dim: int, seed: int) -> LeaderPolicy:
    """A randomly initialised actor with non-trivial normalisation statistics, so the
    normalisation inside the artefacts is exercised."""
    torch.manual_seed(seed)
    pol = LeaderPolicy(dim)
    with torch.no_grad():
        pol.obs_mean.copy_(0.5 * torch.randn(dim))
        pol.obs_std.copy_(0.2 + torch.rand(dim))
        # larger last-layer weights so the tanh outputs spread over [-1, 1]
        pol.net[4].weight.mul_(8.0)
    return pol.eval()


def checkpoint_metadata(layout: LayoutInfo, **overrides: Any) -> dict[str, Any]:
    meta = {"obs_layout_version": layout.version, "obs_layout_hash": layout.hash,
            "action_ranges": {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}, "seed": 7, "env_steps": 1234,
            "train_wall_s": 5.5, "code_commit": "0" * 40, "command": "pytest"}
    meta.update(overrides)
    return meta


@pytest.fixture(scope="session")
def layout() -> LayoutInfo:
    return current_layout(default_version())


@pytest.fixture
def make_checkpoint(tmp_path: Path, layout: LayoutInfo) -> Callable[..., Path]:
    """make_checkpoint(name="leader", seed=0, dim=None, **metadata overrides) -> .pt path."""

    def make(name: str = "leader", seed: int = 0, dim: int | None = None, **overrides: Any) -> Path:
        pol = make_policy(layout.dim if dim is None else dim, seed)
        return save_policy(tmp_path / f"{name}.pt", pol, checkpoint_metadata(layout, **overrides))

    return make


@dataclass
class Exported:
    checkpoint: Path
    out: Path
    ts: Path
    onnx: Path
    manifest: Path
    result: Any


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory, layout: LayoutInfo) -> Exported:
    """One random checkpoint exported once per session (read-only for tests: copy to modify)."""
    root = tmp_path_factory.mktemp("export")
    ckpt = save_policy(root / "leader.pt", make_policy(layout.dim, 3), checkpoint_metadata(layout))
    res = export_policy(ckpt, root / "out", verify_samples=1000)
    return Exported(ckpt, root / "out", root / "out" / TS_NAME, root / "out" / ONNX_NAME,
                    root / "out" / "manifest.json", res)


@pytest.fixture(scope="session")
def shipped_exported(tmp_path_factory: pytest.TempPathFactory) -> Exported | None:
    """The shipped policy exported once (None when the file is missing: the test that uses
    it fails on that)."""
    if not SHIPPED.is_file():
        return None
    root = tmp_path_factory.mktemp("shipped")
    res = export_policy(SHIPPED, root, verify_samples=1000)
    return Exported(SHIPPED, root, root / TS_NAME, root / ONNX_NAME, root / "manifest.json", res)


@pytest.fixture(scope="session")
def random_obs() -> Callable[[int, int, int], np.ndarray]:
    """random_obs(dim, n, seed) -> float32 (n, dim), wider than the normalisation."""

    def make(dim: int, n: int, seed: int) -> np.ndarray:
        return np.random.default_rng(seed).normal(0.0, 1.5, (n, dim)).astype(np.float32)

    return make


@pytest.fixture(scope="session")
def cpp_program(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """deploy/cpp built once per session against the installed wheel's libtorch (cmake and a
    C++ compiler are required: their absence fails the C++ tests, it does not skip them)."""
    cmake = shutil.which("cmake")
    cxx = shutil.which(os.environ.get("CXX", "c++")) or shutil.which("g++")
    # a set-up requirement, not an optional extra: `make test` (CI) installs both
    missing = [name for name, found in (("cmake", cmake), ("a C++ compiler (c++/g++ or $CXX)", cxx)) if found is None]
    if missing:
        pytest.fail(f"deploy/cpp needs {' and '.join(missing)} on PATH; `make test` installs cmake and g++ "
                    "(apt-get), or install them yourself", pytrace=False)
    build = tmp_path_factory.mktemp("cpp-build")
    prefix = subprocess.run([sys.executable, "-c", "import torch.utils; print(torch.utils.cmake_prefix_path)"],
                            capture_output=True, text=True, check=True).stdout.strip()
    cfg = subprocess.run([cmake, "-S", str(CPP_SRC), "-B", str(build), f"-DCMAKE_PREFIX_PATH={prefix}",
                          "-DCMAKE_BUILD_TYPE=Release", f"-DCMAKE_CXX_COMPILER={cxx}"],
                         capture_output=True, text=True, timeout=240)
    assert cfg.returncode == 0, cfg.stdout[-2000:] + cfg.stderr[-2000:]
    bld = subprocess.run([cmake, "--build", str(build), "-j", str(min(2, os.cpu_count() or 1))],
                         capture_output=True, text=True, timeout=280)
    assert bld.returncode == 0, bld.stdout[-3000:] + bld.stderr[-3000:]
    exe = build / "leader_policy"
    assert exe.is_file()
    return exe
