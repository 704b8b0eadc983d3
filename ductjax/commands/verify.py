"""``ductjax verify STUDY.toml [FILE.h5]``: the requirement verdicts of a finished results
file, from its stored metrics and the limits of the study file's ``[requirements]``, without
re-simulating. Writes ``/requirements`` (docs/results-format.md) and prints the verdict table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ductjax.model.config import StudyError

__all__ = ["main", "verify"]


def verify(config: Any, out: Path | None, study_arg: str) -> tuple[Path, dict, bool]:
    """Compute the study's verdicts on its results file (``out`` or its own) and write them.

    The file is chosen by :func:`ductjax.store.target_file` (same samples and model),
    but it must already hold the Monte Carlo metrics of every controller of the study. It is
    written by :func:`ductjax.store.analysis`; verdicts that the file holds already leave
    it as it is, byte for byte.

    Returns:
        The file, the ``/requirements`` tree, and whether the file was rewritten.

    Raises:
        StudyError: no ``[requirements]``, no such file, a file of another study, or one
            without the metrics.
    """
    from ductjax import store
    from ductjax.engine import verdicts

    if not config.requirements.names:
        raise StudyError(f"{study_arg}: has no [requirements] table to verify")
    with store.analysis(config, out, study_arg, group="requirements", need_file=True) as job:
        results = job.results()
        missing = [c for c in config.controller_names if "status" not in results.metrics.get(c, {})]
        if missing:
            raise StudyError(
                f"{job.target}: holds no Monte Carlo metrics of {', '.join(missing)}; run "
                f"`ductjax run {study_arg}` first"
            )
        metrics = results.metrics
        formulas = config.requirements.formulas
        if formulas:  # rho is computed in the simulation: the file's own, for this formula
            from ductjax.engine.verdicts import with_stored_rho

            metrics, missing = with_stored_rho(metrics, results.requirements, formulas)
            if missing:
                raise StudyError(
                    f"{job.target}: holds no robustness of {', '.join(missing)} for the "
                    f"formula the study file gives (it is computed while simulating); run "
                    f"`ductjax run {study_arg} --overwrite`"
                )
        tree = verdicts.verdict_groups(config, metrics)["requirements"]
        if formulas:  # the worst samples' trajectories, simulated by run: kept as they are
            from ductjax.engine.violations import carry_worst

            carry_worst(tree, results.requirements)
        job.write(tree)  # verdicts that are current leave the file byte for byte
    return job.target, tree, job.rewritten


def main(args: Any) -> int:
    from ductjax.engine.verdicts import format_verdicts
    from ductjax.model.config import load_study

    config = load_study(args.study)
    target, tree, rewritten = verify(config, args.out, args.study)
    print(format_verdicts(tree))
    print(
        f"wrote /requirements to {target}"
        if rewritten
        else f"{target}: /requirements is current; the file is left as it was"
    )
    return 0
