"""Arguments and wiring shared by ``uavbridge fly`` and ``uavbridge agent`` (CLI only:
the one place of the runtime that reaches into ``policies``/``deploy``)."""

from __future__ import annotations

import argparse
import importlib
import logging
from pathlib import Path

from uavbridge.commands.common import make_controller
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.leader import LeaderController
from uavbridge.runtime.bus import BusConfig, BusError, zenoh_config
from uavbridge.runtime.faults import FaultConfig
from uavbridge.scenario import Scenario, ScenarioError, resolve_one

log = logging.getLogger(__name__)

CONTROLLERS = ("td3-apf", "apf", "apf-escape")


def add_mission_arguments(p: argparse.ArgumentParser, default_scenario: str | None) -> None:
    p.add_argument("--scenario", "-s", default=default_scenario,
                   help=f"built-in name or JSON file (default: {default_scenario})")
    p.add_argument("--controller", "-c", default=None, choices=CONTROLLERS,
                   help="leader controller (default td3-apf with the shipped policy; apf-escape while none ships)")
    p.add_argument("--policy", default=None, help="td3-apf policy: .pt checkpoint, .ts TorchScript or .onnx")
    p.add_argument("--k-att", type=float, default=None, help="fixed k_att for apf/apf-escape")
    p.add_argument("--k-rep", type=float, default=None, help="fixed k_rep for apf/apf-escape")
    p.add_argument("--no-kf", action="store_true", help="followers use the last sample as is (no Kalman filter)")
    p.add_argument("--inject-loss", type=float, default=0.0, metavar="P", help="drop each received Zenoh sample with probability P")
    p.add_argument("--inject-delay", type=float, default=0.0, metavar="S", help="deliver received Zenoh samples S seconds late")
    p.add_argument("--inject-jitter", type=float, default=0.0, metavar="S",
                   help="plus a uniform extra delay in [0, S] seconds per received Zenoh sample")
    p.add_argument("--inject-reorder", type=float, default=0.0, metavar="P",
                   help="hold each received Zenoh sample back one step with probability P (arrives after its successor)")
    p.add_argument("--inject-duplicate", type=float, default=0.0, metavar="P",
                   help="deliver each received Zenoh sample twice with probability P")
    p.add_argument("--fault-seed", type=int, default=0, help="seed of the fault injector (default 0)")
    p.add_argument("--swarm", default=None, help="swarm name in the Zenoh keys (default: a fresh one per flight)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration (endpoints, TLS, ACL)")


def load_one_scenario(spec: str) -> Scenario:
    try:
        return resolve_one(spec, "a flight")
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def fault_config(args: argparse.Namespace) -> FaultConfig:
    try:
        return FaultConfig(args.inject_loss, args.inject_delay, args.fault_seed, jitter_s=args.inject_jitter,
                           reorder=args.inject_reorder, duplicate=args.inject_duplicate)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def bus_config(args: argparse.Namespace, swarm: str, listen: tuple[str, ...] = ("tcp/127.0.0.1:0",),
               connect: tuple[str, ...] = (), identity: str | None = None) -> BusConfig:
    """The bus configuration, checked before anything starts: the swarm name, the ``{id}``
    identity (an agent's UAV id, ``monitor`` for a ground station; None: one process for
    every agent) and ``--zenoh-config`` (``{id}`` expanded, the file exists and parses)."""
    try:
        bc = BusConfig(swarm=swarm, zenoh_config_file=args.zenoh_config, listen=listen, connect=connect,
                       identity=identity)
    except ValueError as exc:
        raise UserError(f"--swarm: {exc}" if "swarm" in str(exc) else f"identity: {exc}") from None
    if bc.zenoh_config_file:
        try:
            path = bc.config_path()
            if path is None or not path.is_file():
                raise UserError(f"--zenoh-config {path}: no such file")
            zenoh_config(bc)  # parse it now: a bad file is one line, not a failed flight
        except BusError as exc:
            raise UserError(str(exc)) from None
    return bc


def _shipped_policy() -> Path | None:
    try:
        mod = importlib.import_module("policies.controller")
    except ModuleNotFoundError:
        return None
    p = Path(mod.SHIPPED)
    return p if p.is_file() else None


def resolve_controller_name(args: argparse.Namespace) -> str:
    if args.controller is not None:
        return args.controller
    if args.policy or _shipped_policy() is not None:
        return "td3-apf"
    log.warning("no shipped policy in this build: flying apf-escape")
    return "apf-escape"


#: CHOICE: the onboard policy is a batch-1 forward pass per control step; torch's intra-op
#: thread pool only adds jitter to it (and CPU): `uavbridge bench runtime --quick
#: --controller td3-apf` measured tick p99 9.8 ms / 34 % of a core with torch's default
#: threads, 2.5 ms / 25 % with one, on the 2-core build machine. deploy's C++ program and
#: ONNX loader use one thread too.
ONBOARD_TORCH_THREADS = 1


def onboard_inference_threads() -> None:
    """One torch thread for onboard inference (only if torch is loaded: an ONNX policy
    never imports it)."""
    import sys

    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != ONBOARD_TORCH_THREADS:
        torch.set_num_threads(ONBOARD_TORCH_THREADS)


def build_controller(name: str, args: argparse.Namespace, cfg: Config, sc: Scenario) -> LeaderController:
    """The leader's controller; td3-apf from a checkpoint, TorchScript or ONNX artefact."""
    if name != "td3-apf":
        ns = argparse.Namespace(k_att=args.k_att, k_rep=args.k_rep, policy=None)
        return make_controller(name, ns, cfg)
    arena = (float(sc.arena_max_m[0]), float(sc.arena_max_m[1]))
    if args.policy is None and _shipped_policy() is None:
        raise UserError("td3-apf: no shipped policy in this build; give --policy FILE")
    ctl = make_controller("td3-apf", argparse.Namespace(k_att=None, k_rep=None, policy=args.policy), cfg)
    onboard_inference_threads()
    if hasattr(ctl, "arena_max_m"):
        import numpy as np

        ctl.arena_max_m = np.asarray(arena, dtype=float)
    return ctl
