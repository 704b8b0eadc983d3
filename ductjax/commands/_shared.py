"""What several commands share: the ``--out``/``--quiet`` of a command that adds a group to
a study's results file, and the figures of such a group."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ductjax.progress import add_quiet_argument

__all__ = [
    "add_analysis_arguments",
    "add_force_argument",
    "add_study_arguments",
    "add_target_arguments",
    "open_journal",
    "write_group_figures",
]

#: ``--force`` of every command whose size is judged before it runs (ductjax.budget)
FORCE_HELP = (
    "run a study whose estimated memory, disk or run time is over the limits (docs/model.md §9)"
)


def add_force_argument(p: argparse.ArgumentParser) -> None:
    """``--force``: skip the size check of :mod:`ductjax.budget`."""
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
    from ductjax.plots import use_study
    from ductjax.views import group_figures

    use_study(config)
    for f in group_figures(group, tree, out_dir, config=config):
        print(f"wrote {f}")


def open_journal(job: Any, settings: dict[str, Any], command: str, what: str) -> Any:
    """The opened :class:`ductjax.journal.Journal` of an analysis ``job``
    (:func:`ductjax.store.analysis`) keyed by ``settings`` (and the study's fingerprint): the
    units a killed run of the same command with the same key committed are kept, and one
    stderr line says so ("resuming tune: 12 finished descent steps"). The job's write
    removes it."""
    import sys

    journal = job.journal(settings)
    n = len(journal.units())
    if n:
        print(f"resuming {command}: {n} finished {what}", file=sys.stderr)
    return journal
