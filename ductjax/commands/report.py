"""``ductjax report FILE.h5``: the figures and the self-contained ``report.html`` of a results
file (:mod:`ductjax.figures.report`); nothing is re-simulated."""

from __future__ import annotations

import argparse

__all__ = ["main"]


def main(args: argparse.Namespace) -> int:
    from ductjax.commands import load_views
    from ductjax.figures.report import write_figures_and_page
    from ductjax.store import open_results

    load_views()  # a command of one's own may register its group's view

    results = open_results(args.file)
    page, figs = write_figures_and_page(
        results, args.report_dir if args.report_dir is not None else args.file.parent, args.format
    )
    for f in figs:
        print(f"wrote {f}")
    print(f"wrote {page}")
    return 0
