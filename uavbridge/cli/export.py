"""`uavbridge export --policy FILE --out DIR`: write leader.ts, leader.onnx and
manifest.json (see :mod:`deploy.export`), each re-loaded and parity-checked."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.export import PARITY_TOL, export_policy
from deploy.loader import ArtifactError
from uavbridge.cli.args import shipped_policy
from uavbridge.cli.parser import print_json_line
from uavbridge.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default=None, help="policy checkpoint .pt (default: the shipped policies/shipped/leader.pt)")
    p.add_argument("--out", required=True, help="folder for leader.ts, leader.onnx, manifest.json")
    p.add_argument("--format", default="torchscript,onnx", help="comma-separated: torchscript,onnx (default both)")
    p.add_argument("--verify-samples", type=int, default=10_000,
                   help="random observations for the eager-vs-artefact parity check (0 = skip; default 10000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the parity observations (default 0)")
    p.add_argument("--json", action="store_true", help="print the manifest as one JSON object on the last line")


def run(args: argparse.Namespace) -> int:
    policy = Path(args.policy) if args.policy else shipped_policy()
    if not args.policy and not policy.is_file():
        raise UserError(f"no shipped policy at {policy}; give --policy FILE")
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip())
    if args.verify_samples < 0:
        raise UserError("--verify-samples must be >= 0")
    try:
        res = export_policy(policy, args.out, formats, verify_samples=args.verify_samples, seed=args.seed)
    except ArtifactError as exc:
        raise UserError(str(exc)) from None
    meta = res.manifest["metadata"]
    print(f"exported {policy} (layout {meta['obs_layout_version']}, obs_dim {meta['obs_dim']}) to {res.out_dir}")
    for name, entry in res.manifest["files"].items():
        line = f"  {name:12s} {entry['bytes'] / 1024:8.1f} KiB  sha256 {entry['sha256'][:16]}"
        if name in res.parity:
            pr = res.parity[name]
            line += (f"  parity vs eager on {args.verify_samples}: max diff {pr['max_scaled']:.2e} "
                     f"(range-normalised; {pr['max_ratio']:.2f}x the bound {PARITY_TOL:g}"
                     f"{', wider on %d ill-conditioned rows' % pr['ill_conditioned'] if pr['ill_conditioned'] else ''})")
        print(line)
    print(f"  {'manifest.json':12s} written")
    if args.json:
        print_json_line(res.manifest)
    return 0
