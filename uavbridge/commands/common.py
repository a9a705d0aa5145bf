"""Argument helpers shared by sub-commands: scenario sets and leader controllers."""

from __future__ import annotations

import argparse
import importlib

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.leader import ApfController, EscapeController, LeaderController
from uavbridge.scenario import Scenario, ScenarioError, generate, resolve

CONTROLLERS = ("apf", "apf-escape", "td3-apf")


def add_scenario_arguments(p: argparse.ArgumentParser, default: str | None = None) -> None:
    p.add_argument("--scenario", "-s", default=default,
                   help="built-in name, JSON file or folder of JSON files")
    p.add_argument("--generate", metavar="SET", help="generated set instead: validation|train|dynamic|trap")
    p.add_argument("--count", type=int, default=200, help="scenarios to generate (default 200)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")


def scenarios_from_args(args: argparse.Namespace) -> list[Scenario]:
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


def add_controller_arguments(p: argparse.ArgumentParser, multiple: bool = False) -> None:
    p.add_argument("--controller", "-c", default="apf",
                   help=("comma-separated list of " if multiple else "") + "apf | apf-escape | td3-apf (default apf)")
    p.add_argument("--k-att", type=float, default=None, help="fixed k_att for apf/apf-escape (Table II 0.3-1.5)")
    p.add_argument("--k-rep", type=float, default=None, help="fixed k_rep for apf/apf-escape (Table II 50-300)")
    p.add_argument("--policy", default=None, help="td3-apf policy file (default: the shipped policy)")


def controller_names(args: argparse.Namespace) -> list[str]:
    names = [c.strip() for c in args.controller.split(",") if c.strip()]
    for n in names:
        if n not in CONTROLLERS:
            raise UserError(f"--controller: unknown controller {n!r} (one of {', '.join(CONTROLLERS)})")
    if getattr(args, "policy", None) and "td3-apf" not in names:
        raise UserError(f"--policy {args.policy}: only td3-apf flies a policy (add -c td3-apf)")
    return names


def make_controller(name: str, args: argparse.Namespace, cfg: Config) -> LeaderController:
    k_att = cfg.apf.k_att_default if args.k_att is None else args.k_att
    k_rep = cfg.apf.k_rep_default if args.k_rep is None else args.k_rep
    if not (cfg.apf.k_att_min <= k_att <= cfg.apf.k_att_max):
        raise UserError(f"--k-att {k_att} outside Table II's range [{cfg.apf.k_att_min}, {cfg.apf.k_att_max}]")
    if not (cfg.apf.k_rep_min <= k_rep <= cfg.apf.k_rep_max):
        raise UserError(f"--k-rep {k_rep} outside Table II's range [{cfg.apf.k_rep_min}, {cfg.apf.k_rep_max}]")
    if name == "apf":
        return ApfController(cfg, k_att, k_rep)
    if name == "apf-escape":
        return EscapeController(cfg, k_att, k_rep)
    # td3-apf: the CLI is the one place allowed to reach into policies/ and deploy/
    if args.policy and str(args.policy).lower().endswith((".ts", ".onnx")):
        try:
            loader = importlib.import_module("deploy.loader")
        except ModuleNotFoundError:
            raise UserError("TorchScript/ONNX policies need deploy/ (missing in this build)") from None
        try:
            art = loader.load_policy_artifact(args.policy)
        except loader.ArtifactError as exc:
            raise UserError(str(exc)) from None
        from uavbridge.policy_leader import PolicyController

        return PolicyController(art.gains, cfg, art.layout_version)
    try:
        mod = importlib.import_module("policies.controller")
    except ModuleNotFoundError:
        raise UserError("td3-apf is not available in this build (policies/ missing)") from None
    return mod.load_controller(args.policy, cfg)
