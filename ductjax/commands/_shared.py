"""What several commands share: the ``--out``/``--quiet`` of a command that adds a group to
a study's results file, and the figures of such a group."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from ductjax.base.progress import add_quiet_argument

__all__ = [
    "add_analysis_arguments",
    "add_force_argument",
    "add_study_arguments",
    "add_target_arguments",
    "AnalysisRun",
    "open_journal",
    "run_analysis",
    "write_group_figures",
]

#: ``--force`` of every command whose size is judged before it runs (ductjax.engine.budget)
FORCE_HELP = (
    "run a study whose estimated memory, disk or run time is over the limits (docs/model.md §9)"
)


def add_force_argument(p: argparse.ArgumentParser) -> None:
    """``--force``: skip the size check of :mod:`ductjax.engine.budget`."""
    p.add_argument("--force", action="store_true", help=FORCE_HELP)


def add_target_arguments(p: argparse.ArgumentParser) -> None:
    """``--out`` and ``--quiet`` of every command that adds its group to a study's results
    file chosen by :func:`ductjax.store.target_file`."""
    p.add_argument(
        "--out",
        type=Path,
        help="write to this file instead of the study's results file (made if absent)",
    )
    add_quiet_argument(p)


def add_study_arguments(p: argparse.ArgumentParser, what: str = "study file (TOML)") -> None:
    """The study file, then :func:`add_target_arguments`."""
    p.add_argument("study", help=what)
    add_target_arguments(p)


def add_analysis_arguments(p: argparse.ArgumentParser) -> None:
    """The study file, :func:`add_target_arguments` and :func:`add_force_argument`."""
    add_study_arguments(p)
    add_force_argument(p)


def write_group_figures(config: Any, group: str, tree: dict[str, Any], out_dir: Path) -> None:
    """Draw the figures of ``/<group>`` (drawn by the report module, so that they look the
    same in the report), in the study's controller colours, and print their paths."""
    from ductjax.figures.plots import use_study
    from ductjax.figures.views import group_figures

    use_study(config)
    for f in group_figures(group, tree, out_dir, config=config):
        print(f"wrote {f}")


class AnalysisRun:
    """What the compute step of an analysis command is given by :func:`run_analysis`: its
    arguments, the study, the writer's job (:func:`ductjax.store.analysis`, under the study's
    lock) and the progress display; and what it leaves for the write: the path the
    "wrote" line names (``written``, default ``/<group>``) and the side files to write
    after the group (``files``: path -> text, as ``tune``'s gains snippet). After the write,
    ``tree`` is the group as the file holds it (merged), for the command's ``format``.

    Attributes:
        args, config, job, progress: the command's arguments, the study, the job, the display.
        checked: what the command's ``check`` returned (its controllers, metric, ...).
    """

    def __init__(self, args: argparse.Namespace, config: Any, job: Any, checked: Any) -> None:
        self.args, self.config, self.job, self.checked = args, config, job, checked
        self.progress: Any = None
        self.written = f"/{job.group}"
        self.files: dict[Path, str] = {}
        self.tree: dict[str, Any] = {}  # the group as the file holds it after the write

    def journal(self, settings: dict[str, Any], what: str) -> Any:
        """:func:`open_journal` of this run's job, its stderr line naming the command."""
        return open_journal(self.job, settings, command=self.args.command, what=what)


def run_analysis(
    args: argparse.Namespace,
    *,
    group: str,
    compute: Callable[[AnalysisRun], tuple[Mapping[str, Any], Any]],
    format: Callable[[Any, AnalysisRun], str],
    check: Callable[[argparse.Namespace, Any], Any] | None = None,
    figures: bool = False,
) -> int:
    """The one writer of every analysis command (docs/results-format.md, "How an analysis
    command writes its group"): load the study, ``check(args, config)`` its flags (a
    StudyError before anything runs), judge its size (:func:`ductjax.engine.budget.check_command`),
    then under the study's writer lock (:func:`ductjax.store.analysis`: the target's
    fingerprint checked there, and again at the write) ``compute(run)`` -> (trees, result),
    merge ``trees`` into ``/<group>`` of the file as it is at the write (made if absent; the
    other controllers' members are kept) and write the side files; then print
    ``format(result, run)``, the "wrote" lines and, with ``figures``, draw the group's
    figures. Returns the exit status 0.
    """
    from ductjax import store
    from ductjax.analysis.study import study_draws
    from ductjax.base.progress import Progress
    from ductjax.engine import budget
    from ductjax.model.config import load_study

    config = load_study(args.study)
    checked = None if check is None else check(args, config)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)

    overwrite = getattr(args, "overwrite", False)
    with store.analysis(
        config, args.out, args.study, group=group, draws=study_draws, overwrite=overwrite
    ) as job:
        run = AnalysisRun(args, config, job, checked)
        with Progress(args.command, quiet=args.quiet) as run.progress:
            trees, result = compute(run)
        # the file as it is at the write must still be of this study (the lock keeps every
        # ductjax writer out, not a hand that replaced it meanwhile)
        store.target_file(config, job.target, args.study)
        run.tree = job.write(trees)
        for path, text in run.files.items():
            path.write_text(text)
    print(format(result, run))
    print(f"wrote {run.written} to {job.target}")
    for path in run.files:
        print(f"wrote {path}")
    if figures:
        write_group_figures(config, group, run.tree, job.target.parent)
    return 0


def open_journal(job: Any, settings: dict[str, Any], *, command: str, what: str) -> Any:
    """The opened :class:`ductjax.store.journal.Journal` of an analysis ``job``
    (:func:`ductjax.store.analysis`) keyed by ``settings`` (and the study's fingerprint): the
    units a killed run of the same command with the same key committed are kept, and one
    stderr line says so ("resuming tune: 12 finished descent steps"; a search's ascent in
    progress, ``<unit>.ascent``, is said apart, and the helper units of worst-case and margin,
    ``<unit>.nominal`` and the cross-table rows ``cross.*``, are not counted). The job's write
    removes it."""
    import sys

    journal = job.journal(settings)
    units = journal.units()
    if units:
        ascents = sum(u.endswith(".ascent") for u in units)
        n = sum(
            not u.endswith((".ascent", ".nominal")) and not u.startswith("cross.") for u in units
        )
        print(
            f"resuming {command}: {n} finished {what}"
            + (f", {ascents} ascent(s) in progress" if ascents else ""),
            file=sys.stderr,
        )
    return journal
