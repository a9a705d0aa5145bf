"""The argument sets sub-commands share, each defined once, and the controller factory.

* scenario: ``--scenario`` (+ ``--generate/--count/--seed`` where a command flies sets);
* controller: ``--controller/--policy/--k-att/--k-rep`` over :data:`CONTROLLERS`, one
  default (:data:`DEFAULT_CONTROLLER`), built by :func:`make_controller` from plain values;
* fault injection: ``--inject-*`` and ``--fault-seed`` -> :class:`FaultConfig`;
* swarm: ``--no-kf``, ``--swarm``, ``--zenoh-config`` -> :class:`BusConfig`.

This module (with the rest of :mod:`uavbridge.cli`) is the one place of ``uavbridge`` that
reaches into ``policies/`` and ``deploy/``: the runtime and the flight library receive a
ready :class:`LeaderController`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from importlib import resources
from pathlib import Path


from uavbridge.cli import airframe_flag
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.leader import ApfController, EscapeController, LeaderController
from uavbridge.runtime.bus import BusConfig, BusError, zenoh_config
from uavbridge.runtime.faults import FaultConfig
from uavbridge.scenario import Scenario, ScenarioError, generate, resolve, resolve_one

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------- scenario


def add_scenario_arguments(p: argparse.ArgumentParser, default: str | None = None, sets: bool = False) -> None:
    """``--scenario`` (``default``: None = required unless ``--generate``); ``sets``: a
    command that flies many scenarios also takes a folder and ``--generate/--count/--seed``."""
    what = "built-in name, JSON file or folder of JSON files" if sets else "built-in name or JSON file"
    p.add_argument("--scenario", "-s", default=default,
                   help=what + (f" (default: {default})" if default else ""))
    if sets:
        p.add_argument("--generate", metavar="SET", help="generated set instead: validation|train|dynamic|trap")
        p.add_argument("--count", type=int, default=200, help="scenarios to generate (default 200)")
        p.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")


def scenarios_from_args(args: argparse.Namespace) -> list[Scenario]:
    """The scenarios of :func:`add_scenario_arguments` with ``sets=True``."""
    try:
        if args.generate:
            if args.count <= 0:
                raise UserError("--count must be > 0")
            # a formation run keeps the start area clear for the six-UAV wedge (generator's option)
            return generate(args.generate, args.count, args.seed, formation=bool(getattr(args, "formation", False)))
        if not args.scenario:
            raise UserError("give --scenario NAME|FILE|DIR or --generate SET")
        return resolve(args.scenario)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def load_one_scenario(spec: str, what: str = "a flight") -> Scenario:
    """One scenario (built-in name or JSON file) for ``what``; a bad one is a UserError."""
    try:
        return resolve_one(spec, what)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


# ---------------------------------------------------------------------------- controller
CONTROLLERS = ("td3-apf", "apf", "apf-escape")
#: every command's default: the TD3-APF leader with the shipped policy (apf-escape, with a
#: warning, in a build that ships no policy and is given no --policy)
DEFAULT_CONTROLLER = "td3-apf"
FALLBACK_CONTROLLER = "apf-escape"

#: CHOICE: the onboard policy is a batch-1 forward pass per control step; torch's intra-op
#: thread pool only adds jitter to it (and CPU): `uavbridge bench runtime --quick
#: --controller td3-apf` measured tick p99 9.8 ms / 34 % of a core with torch's default
#: threads, 2.5 ms / 25 % with one, on the 2-core build machine. deploy's C++ program and
#: ONNX loader use one thread too.
ONBOARD_TORCH_THREADS = 1


def add_controller_arguments(p: argparse.ArgumentParser, multiple: bool = False) -> None:
    p.add_argument("--controller", "-c", default=None, metavar="NAME" + (",NAME..." if multiple else ""),
                   help=("comma-separated list of " if multiple else "") + f"{' | '.join(CONTROLLERS)} "
                        f"(default {DEFAULT_CONTROLLER} with the shipped policy; {FALLBACK_CONTROLLER} in a "
                        "build without one)")
    p.add_argument("--policy", default=None,
                   help="td3-apf policy: .pt checkpoint, .ts TorchScript or .onnx (default: the shipped policy)")
    p.add_argument("--k-att", type=float, default=None, help="fixed k_att for apf/apf-escape (Table II 0.3-1.5)")
    p.add_argument("--k-rep", type=float, default=None, help="fixed k_rep for apf/apf-escape (Table II 50-300)")


def shipped_policy() -> Path:
    """policies/shipped/leader.pt of the installed package (may not exist)."""
    return Path(str(resources.files("policies") / "shipped" / "leader.pt"))


def default_controller(policy: str | None = None) -> str:
    """:data:`DEFAULT_CONTROLLER`, or :data:`FALLBACK_CONTROLLER` when it has no policy to fly."""
    if policy or shipped_policy().is_file():
        return DEFAULT_CONTROLLER
    log.warning("no shipped policy in this build: flying %s", FALLBACK_CONTROLLER)
    return FALLBACK_CONTROLLER


def controller_names(args: argparse.Namespace) -> list[str]:
    """The controller(s) of ``--controller`` (the default when not given), checked."""
    if args.controller is None:
        names = [default_controller(args.policy)]
    else:
        names = [c.strip() for c in args.controller.split(",") if c.strip()]
    if not names:
        raise UserError("--controller: give a controller name")
    for n in names:
        if n not in CONTROLLERS:
            raise UserError(f"--controller: unknown controller {n!r} (one of {', '.join(CONTROLLERS)})")
    if args.policy and "td3-apf" not in names:
        raise UserError(f"--policy {args.policy}: only td3-apf flies a policy (add -c td3-apf)")
    return names


def controller_name(args: argparse.Namespace) -> str:
    """The one controller of a command that flies one."""
    names = controller_names(args)
    if len(names) != 1:
        raise UserError("--controller: give one controller")
    return names[0]


def make_controller(name: str, k_att: float | None, k_rep: float | None, policy: str | None,
                    cfg: Config) -> LeaderController:
    """Controller ``name`` of :data:`CONTROLLERS`: apf/apf-escape with gains ``k_att``,
    ``k_rep`` (None: Table II's defaults; checked against its ranges); td3-apf with
    ``policy`` (.pt checkpoint or None = the shipped one; .ts TorchScript or .onnx artefact)."""
    if name not in CONTROLLERS:
        raise UserError(f"unknown controller {name!r} (one of {', '.join(CONTROLLERS)})")
    ka = cfg.apf.k_att_default if k_att is None else k_att
    kr = cfg.apf.k_rep_default if k_rep is None else k_rep
    if not (cfg.apf.k_att_min <= ka <= cfg.apf.k_att_max):
        raise UserError(f"--k-att {ka} outside Table II's range [{cfg.apf.k_att_min}, {cfg.apf.k_att_max}]")
    if not (cfg.apf.k_rep_min <= kr <= cfg.apf.k_rep_max):
        raise UserError(f"--k-rep {kr} outside Table II's range [{cfg.apf.k_rep_min}, {cfg.apf.k_rep_max}]")
    if name == "apf":
        return ApfController(cfg, ka, kr)
    if name == "apf-escape":
        return EscapeController(cfg, ka, kr)
    if policy is None and not shipped_policy().is_file():
        raise UserError("td3-apf: no shipped policy in this build; give --policy FILE")
    # td3-apf: imported here, not at the top, so that apf flights and followers never load torch
    try:
        from deploy.artifact import ArtifactError, load_leader_controller
    except ModuleNotFoundError as exc:
        raise UserError(f"td3-apf needs the Python package {exc.name!r}, which is not installed") from None
    try:
        return load_leader_controller(policy, cfg)
    except ArtifactError as exc:
        raise UserError(str(exc)) from None
    except ModuleNotFoundError as exc:  # e.g. onnxruntime for an .onnx policy
        raise UserError(f"td3-apf policy {policy}: needs the Python package {exc.name!r}, which is not installed") from None


def make_onboard_controller(name: str, k_att: float | None, k_rep: float | None, policy: str | None,
                            cfg: Config) -> LeaderController:
    """:func:`make_controller` set up to fly onboard (``uavbridge fly``/``agent``): for
    td3-apf, :data:`ONBOARD_TORCH_THREADS` torch threads when torch is loaded (an ONNX policy
    never imports it); the classical controllers leave torch alone. (The mission's arena
    reaches the controller through each step's LeaderContext.)"""
    ctl = make_controller(name, k_att, k_rep, policy, cfg)
    if name != "td3-apf":
        return ctl
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != ONBOARD_TORCH_THREADS:
        torch.set_num_threads(ONBOARD_TORCH_THREADS)
    return ctl


# ---------------------------------------------------------------------------- airframe
add_airframe_argument = airframe_flag.add_airframe_argument
config_with_airframe = airframe_flag.config_with_airframe


# ---------------------------------------------------------------------------- fault injection
def add_fault_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of :class:`FaultConfig` (``FaultConfig.to_argv`` writes them back)."""
    p.add_argument("--inject-loss", type=float, default=0.0, metavar="P", help="drop each received Zenoh sample with probability P")
    p.add_argument("--inject-delay", type=float, default=0.0, metavar="S", help="deliver received Zenoh samples S seconds late")
    p.add_argument("--inject-jitter", type=float, default=0.0, metavar="S",
                   help="plus a uniform extra delay in [0, S] seconds per received Zenoh sample")
    p.add_argument("--inject-reorder", type=float, default=0.0, metavar="P",
                   help="hold each received Zenoh sample back one step with probability P (arrives after its successor)")
    p.add_argument("--inject-duplicate", type=float, default=0.0, metavar="P",
                   help="deliver each received Zenoh sample twice with probability P")
    p.add_argument("--fault-seed", type=int, default=0, help="seed of the fault injector (default 0)")


def fault_config(args: argparse.Namespace) -> FaultConfig:
    try:
        return FaultConfig(args.inject_loss, args.inject_delay, args.fault_seed, jitter_s=args.inject_jitter,
                           reorder=args.inject_reorder, duplicate=args.inject_duplicate)
    except ValueError as exc:
        raise UserError(str(exc)) from None


# ---------------------------------------------------------------------------- swarm / Zenoh
def add_swarm_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-kf", action="store_true", help="followers use the last sample as is (no Kalman filter)")
    p.add_argument("--swarm", default=None, help="swarm name in the Zenoh keys (default: a fresh one per flight)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration (endpoints, TLS, ACL)")


def bus_config(zenoh_config_file: str | None, swarm: str, listen: tuple[str, ...] = ("tcp/127.0.0.1:0",),
               connect: tuple[str, ...] = (), identity: str | None = None) -> BusConfig:
    """The bus configuration, checked before anything starts: the swarm name, the ``{id}``
    identity (an agent's UAV id, ``monitor`` for a ground station; None: one process for
    every agent) and ``--zenoh-config`` (``{id}`` expanded, the file exists and parses)."""
    try:
        bc = BusConfig(swarm=swarm, zenoh_config_file=zenoh_config_file, listen=listen, connect=connect,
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
