"""``ductjax report FILE.h5``: the figures and the self-contained ``report.html`` of a results
file (:mod:`ductjax.report`); nothing is re-simulated."""

from __future__ import annotations

import argparse
from pathlib import Path

from ductjax.report import FORMATS

__all__ = ["HELP", "add_arguments", "main"]

HELP = "figures and a self-contained report.html from a results file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="results file (HDF5, schema ductjax-study/2 or /1)")
    p.add_argument("--out", type=Path, help="output directory (default: the file's directory)")
    p.add_argument("--format", choices=FORMATS, default="png", help="figure format (default png)")


def main(args: argparse.Namespace) -> int:
    import importlib

    from ductjax.commands import COMMANDS
    from ductjax.report import write_figures_and_page
    from ductjax.store import open_results

    for name in COMMANDS.values():  # a command module may register its group's view
        importlib.import_module(f"ductjax.commands.{name}")

    results = open_results(args.file)
    page, figs = write_figures_and_page(
        results, args.out if args.out is not None else args.file.parent, args.format
    )
    for f in figs:
        print(f"wrote {f}")
    print(f"wrote {page}")
    return 0
