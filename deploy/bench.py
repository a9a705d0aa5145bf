"""`uavbridge bench export`: batch-1, single-thread inference latency of the leader policy
as eager PyTorch, TorchScript from Python, TorchScript from C++ (deploy/cpp in ``--bench``
mode) and ONNX Runtime — median and p99 — plus load time, artefact and library sizes.

Figures, not a timed test. The backends are measured in interleaved rounds so that load
from other processes hits them alike; ratios are to eager measured in the same run.
Targets (issue 6): TorchScript >= 1.5x faster than eager; fastest median <= 20 us.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from uavbridge.errors import UserError

log = logging.getLogger(__name__)

CPP_SRC = Path(__file__).resolve().parent / "cpp"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default=None,
                   help="policy checkpoint .pt (default: the shipped policy; a random one of the default layout if none)")
    p.add_argument("--calls", type=int, default=20_000, help="timed batch-1 calls per backend (default 20000)")
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds the calls are split into (default 10)")
    p.add_argument("--cpp-build", default=None,
                   help="build folder for deploy/cpp (default: a temporary folder; reused when it already holds the program)")
    p.add_argument("--no-cpp", action="store_true", help="skip building and timing the C++ program")
    p.add_argument("--json", action="store_true", help="print all figures as one JSON object on the last line")


def _percentiles(us: np.ndarray) -> dict[str, float]:
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "calls": int(us.size)}


def _time_calls(fn: Callable[[], Any], n: int) -> np.ndarray:
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out / 1000.0


def _source_policy(arg: str | None, tmp: Path) -> tuple[Path, str]:
    from policies.controller import SHIPPED

    if arg:
        return Path(arg), "given"
    shipped = SHIPPED
    if shipped.is_file():
        return shipped, "shipped"
    import torch

    from deploy.artifact import current_layout, default_version
    from policies.checkpoint import save_policy
    from policies.networks import LeaderPolicy

    lay = current_layout(default_version())
    torch.manual_seed(0)
    path = save_policy(tmp / "random.pt", LeaderPolicy(lay.dim).eval(),
                       {"obs_layout_version": lay.version, "obs_layout_hash": lay.hash, "seed": 0,
                        "note": "random weights: no shipped policy yet"})
    return path, f"random (no shipped policy; layout {lay.version})"


def build_cpp(build_dir: Path) -> Path:
    """Configure and build deploy/cpp into ``build_dir``; the program's path."""
    exe = build_dir / "leader_policy"
    if exe.is_file():
        return exe
    cmake = shutil.which("cmake")
    if cmake is None:
        raise UserError("cmake not found (use --no-cpp)")
    import torch.utils

    cfg = subprocess.run([cmake, "-S", str(CPP_SRC), "-B", str(build_dir), "-DCMAKE_BUILD_TYPE=Release",
                          f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}"], capture_output=True, text=True)
    if cfg.returncode != 0:
        raise UserError(f"cmake configure of deploy/cpp failed: {cfg.stderr.strip().splitlines()[-1:]}")
    bld = subprocess.run([cmake, "--build", str(build_dir), "-j", str(min(2, os.cpu_count() or 1))],
                         capture_output=True, text=True)
    if bld.returncode != 0 or not exe.is_file():
        raise UserError("building deploy/cpp failed (run cmake by hand to see the compiler output)")
    return exe


def library_sizes() -> dict[str, int]:
    """Bytes of the shared libraries an embedded target needs for each runtime."""
    import torch

    out: dict[str, int] = {}
    lib = Path(torch.__file__).parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch.so", "libc10.so", "libgomp.so.1"):
        if (lib / name).is_file():
            out[f"libtorch/{name}"] = (lib / name).stat().st_size
    try:
        import onnxruntime

        capi = Path(onnxruntime.__file__).parent / "capi"
        for p in sorted(capi.glob("*.so*")):
            out[f"onnxruntime/{p.name}"] = p.stat().st_size
    except ImportError:
        pass
    return out


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from deploy.artifact import ONNX_NAME, TS_NAME, ArtifactError, load_policy_artifact
    from deploy.export import export_policy

    if args.calls < 100 or args.rounds < 1:
        raise UserError("--calls must be >= 100 and --rounds >= 1")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="uavbridge-bench-export-") as tmpd:
        tmp = Path(tmpd)
        src, origin = _source_policy(args.policy, tmp)
        try:
            export_policy(src, tmp / "out", verify_samples=1000)
        except ArtifactError as exc:
            raise UserError(str(exc)) from None
        paths = {"eager": src, "torchscript": tmp / "out" / TS_NAME, "onnx": tmp / "out" / ONNX_NAME}
        load_ms: dict[str, float] = {}
        loaded = {}
        for name, p in paths.items():
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                loaded[name] = load_policy_artifact(p, onnx_threads=1)
                times.append((time.perf_counter() - t0) * 1000.0)
            load_ms[name] = float(np.median(times))
        dim = loaded["eager"].obs_dim
        obs_np = np.random.default_rng(0).standard_normal((1, dim)).astype(np.float32)
        obs_t = torch.from_numpy(obs_np)
        eager_mod, ts_mod, sess = loaded["eager"].module, loaded["torchscript"].module, loaded["onnx"].module
        in_name = sess.get_inputs()[0].name
        calls: dict[str, Callable[[], Any]] = {
            "eager": lambda: eager_mod.gains(obs_t),
            "torchscript": lambda: ts_mod(obs_t),
            "onnx": lambda: sess.run(None, {in_name: obs_np}),
            "eager via loader": lambda: loaded["eager"].gains(obs_np),
            "torchscript via loader": lambda: loaded["torchscript"].gains(obs_np),
            "onnx via loader": lambda: loaded["onnx"].gains(obs_np),
        }
        per_round = max(args.calls // args.rounds, 1)
        samples: dict[str, list[np.ndarray]] = {k: [] for k in calls}
        with torch.inference_mode():
            for fn in calls.values():  # warm-up: TorchScript's profiling executor optimises after a few calls
                _time_calls(fn, 500)
            for _ in tqdm(range(args.rounds), desc="bench export", unit="round", file=sys.stderr):
                for k, fn in calls.items():
                    samples[k].append(_time_calls(fn, per_round))
        lat = {k: _percentiles(np.concatenate(v)) for k, v in samples.items()}
        cpp: dict[str, Any] | None = None
        binary_bytes = None
        if not args.no_cpp:
            build_dir = Path(args.cpp_build) if args.cpp_build else tmp / "cpp-build"
            exe = build_cpp(build_dir)
            binary_bytes = exe.stat().st_size
            res = subprocess.run([str(exe), str(paths["torchscript"]), "--bench", str(args.calls), "--threads", "1"],
                                 capture_output=True, text=True, timeout=600)
            if res.returncode != 0:
                raise UserError(f"leader_policy --bench failed: {res.stderr.strip()[:200]}")
            cpp = json.loads(res.stdout)
            lat["torchscript (C++)"] = {"median_us": cpp["median_us"], "p99_us": cpp["p99_us"], "calls": cpp["n"]}
            load_ms["torchscript (C++)"] = cpp["load_ms"]
        sizes = {name: p.stat().st_size for name, p in paths.items()}
    eager_med = lat["eager"]["median_us"]
    main_rows = ["eager", "torchscript", "torchscript (C++)", "onnx"]
    fastest = min((k for k in main_rows if k in lat), key=lambda k: lat[k]["median_us"])
    ts_ratio = eager_med / lat["torchscript"]["median_us"]
    figures = {
        "policy": origin, "obs_dim": dim, "threads": 1, "latency": lat, "load_ms": load_ms,
        "artefact_bytes": sizes, "cpp_binary_bytes": binary_bytes, "library_bytes": library_sizes(),
        "speedup_vs_eager": {k: eager_med / v["median_us"] for k, v in lat.items()},
        "fastest": fastest,
        "targets": {"torchscript_ge_1.5x_eager": ts_ratio >= 1.5,
                    "fastest_median_le_20us": lat[fastest]["median_us"] <= 20.0},
        "torch": torch.__version__,
    }
    print(f"leader policy ({origin}), obs_dim {dim}, batch 1, 1 thread, {args.calls} calls per backend")
    print(f"{'backend':24s} {'median us':>10s} {'p99 us':>10s} {'x eager':>8s} {'load ms':>9s} {'size KiB':>9s}")
    for k, v in lat.items():
        base = k.replace(" via loader", "")
        base = "torchscript" if base == "torchscript (C++)" else base
        load = load_ms.get(k)
        size = sizes.get(base) if (k == base or k == "torchscript (C++)") else None
        print(f"{k:24s} {v['median_us']:10.1f} {v['p99_us']:10.1f} {eager_med / v['median_us']:8.2f} "
              f"{'' if load is None else f'{load:9.1f}':>9s} {'' if size is None else f'{size / 1024:9.1f}':>9s}")
    if binary_bytes is not None:
        print(f"C++ program: {binary_bytes / 1024:.0f} KiB, plus libtorch "
              f"{sum(v for k, v in figures['library_bytes'].items() if k.startswith('libtorch/')) / 2**20:.0f} MiB")
    ort = sum(v for k, v in figures["library_bytes"].items() if k.startswith("onnxruntime/"))
    if ort:
        print(f"ONNX Runtime (Python wheel's shared objects): {ort / 2**20:.0f} MiB")
    print(f"TorchScript vs eager: {ts_ratio:.2f}x (target >= 1.5x: {'met' if ts_ratio >= 1.5 else 'NOT met'}); "
          f"fastest: {fastest} {lat[fastest]['median_us']:.1f} us median "
          f"(target <= 20 us: {'met' if lat[fastest]['median_us'] <= 20.0 else 'NOT met'})")
    if args.json:
        from uavbridge.cli.parser import print_json_line

        print_json_line(figures)
    return 0
