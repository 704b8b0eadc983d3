"""``ductjax bench``: the engine against NumPy, scipy and numba ports of the same closed loop
(:mod:`ductjax.analysis.bench`), with the machine it ran on."""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["main"]


def main(args: argparse.Namespace) -> int:
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    for name, value in (
        ("--batch", args.batch),
        ("--substeps", args.substeps),
        ("--repeat", args.repeat),
        ("--scipy-trajectories", args.scipy_trajectories),
    ):
        if value < 1:
            print(f"ductjax bench: error: {name} must be >= 1, got {value}", file=sys.stderr)
            return 2
    if not args.horizon > 0:
        print(f"ductjax bench: error: --horizon must be > 0, got {args.horizon}", file=sys.stderr)
        return 2
    from ductjax.analysis.bench import format_report, run_bench
    from ductjax.base.progress import Progress

    try:
        report = run_bench(
            args.batch,
            args.horizon,
            args.substeps,
            peers=peers,
            repeat=args.repeat,
            scipy_trajectories=args.scipy_trajectories,
            progress=Progress("bench", quiet=args.quiet),
        )
    except ValueError as exc:
        print(f"ductjax bench: error: {exc}", file=sys.stderr)
        return 2
    report["command"] = (
        f"ductjax bench --batch {args.batch} --horizon {args.horizon:g} "
        f"--substeps {args.substeps} --peers {','.join(peers)} "
        f"--repeat {args.repeat} --scipy-trajectories {args.scipy_trajectories}"
    )
    print(format_report(report))
    for name, e in report["peers"].items():
        if e["status"] == "error":
            print(f"\n{name} failed: {e['error']}\n{e['stderr']}", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")
    if not report["ok"]:
        print("ductjax bench: a peer failed or disagrees with the engine", file=sys.stderr)
        return 1
    return 0
