"""``ductjax rare STUDY.toml``: the probability of failing the study's requirements by subset
simulation, for failures too rare for plain Monte Carlo (:mod:`ductjax.rare`); written to
``/rare``."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from ductjax.commands._shared import add_force_argument, add_target_arguments, open_journal
from ductjax.config import StudyError

__all__ = ["HELP", "add_arguments", "main"]

HELP = "P(fail) of the requirements by subset simulation, for rare failures (down to 1e-5)"


def add_arguments(p: Any) -> None:
    p.add_argument("study", help="study file (TOML) with a [requirements] table")
    p.add_argument(
        "--controller",
        action="append",
        help="only this controller (repeatable; default: every one of the study)",
    )
    add_target_arguments(p)
    add_force_argument(p)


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


def main(args: argparse.Namespace) -> int:
    from ductjax import budget, store
    from ductjax.config import load_study
    from ductjax.progress import Progress
    from ductjax.rare import format_rare, rare_tree, run_rare

    config = load_study(args.study)
    ctrls = _controllers(args, config)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)
    with store.analysis(config, args.out, args.study, group="rare") as job:
        # The finished subset levels of a killed run with the same settings (ductjax.journal);
        # the limits count, though the fingerprint leaves them out: they make the limit state
        key = {
            "rare": dataclasses.asdict(config.rare),
            "limits": list(config.requirements.limits),
            "controllers": ctrls,
        }
        if config.requirements.formulas:  # so do the formulas
            key["formulas"] = [list(f) for f in config.requirements.formulas]
        journal = open_journal(job, key, "rare", "subset levels")
        results, secs = {}, {}
        with Progress("rare", quiet=args.quiet) as shown:
            for c in ctrls:
                results[c], secs[c] = run_rare(config, c, shown, journal=journal)
        tree = job.write(rare_tree(config, results, secs))
    print(format_rare(tree))
    print(f"wrote /rare to {job.target}")
    return 0
