"""``ductjax rare STUDY.toml``: the probability of failing the study's requirements by subset
simulation, for failures too rare for plain Monte Carlo (:mod:`ductjax.analysis.rare`); written to
``/rare``."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from ductjax.commands._shared import (
    AnalysisRun,
    run_analysis,
)
from ductjax.model.config import StudyError

__all__ = ["main"]


def _controllers(args: argparse.Namespace, config: Any) -> list[str]:
    """The controllers to run; a study or flag that cannot run raises StudyError before
    anything runs."""

    if not config.requirements.names:
        raise StudyError(
            f"{args.study}: has no [requirements] table: subset simulation "
            "estimates the probability of failing them"
        )
    names = config.controller_names
    ctrls = args.controller or list(names)
    for c in ctrls:
        if c not in names:
            raise StudyError(
                f"--controller: {c!r} is not a controller of the study ({', '.join(names)})"
            )
    if not config.uncertainty:
        raise StudyError("[uncertainty]: is empty; nothing is random to estimate over")
    return ctrls


def _compute(run: AnalysisRun) -> tuple[dict, None]:
    """Subset simulation of each controller of ``run.checked``: the ``/rare`` tree."""
    from ductjax.analysis.rare import rare_tree, run_rare

    config, ctrls = run.config, run.checked
    # The finished subset levels of a killed run with the same settings (ductjax.store.journal);
    # the limits count, though the fingerprint leaves them out: they make the limit state
    key = {
        "rare": dataclasses.asdict(config.rare),
        "limits": list(config.requirements.limits),
        "controllers": ctrls,
    }
    if config.requirements.formulas:  # so do the formulas
        key["formulas"] = [list(f) for f in config.requirements.formulas]
    journal = run.journal(key, "subset levels")
    results, secs = {}, {}
    for c in ctrls:
        results[c], secs[c] = run_rare(config, c, run.progress, journal=journal)
    return rare_tree(config, results, secs), None


def _format(_: None, run: AnalysisRun) -> str:
    from ductjax.analysis.rare import format_rare

    return format_rare(run.tree)  # the group as written: every controller it holds


def main(args: argparse.Namespace) -> int:
    return run_analysis(args, group="rare", compute=_compute, format=_format, check=_controllers)
