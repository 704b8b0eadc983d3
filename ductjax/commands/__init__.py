"""The ``ductjax`` command line: one module per command in this package.

Each command module defines ``HELP``, ``add_arguments(parser)`` and ``main(args) -> int``. It
parses its arguments, loads and validates the study (a bad study exits with status 2 before
anything is written), calls the analysis modules, which compute and return data, and writes
what they return: the group, the printed table, the figures. An analysis command computes and
writes its group inside :func:`ductjax.store.analysis`, the one writer (the study's lock held
throughout, the file chosen by :func:`ductjax.store.target_file`). Heavy imports stay inside
``main``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ductjax.commands import _interrupt
from ductjax.config import StudyError

__all__ = ["COMMANDS", "build_parser", "main"]

#: command name -> its module in this package, in the order ``ductjax --help`` lists them
COMMANDS: dict[str, str] = {
    "simulate": "simulate",
    "run": "run",
    "report": "report",
    "verify": "verify",
    "sensitivity": "sensitivity",
    "tune": "tune",
    "gsa": "gsa",
    "worst-case": "worst_case",
    "margin": "margin",
    "rare": "rare",
    "bench": "bench",
}


def _module(name: str):
    return importlib.import_module(f"ductjax.commands.{COMMANDS[name]}")


#: optional package -> the extra that installs it
_EXTRA_OF = {
    "optax": "tuning",
    "SALib": "gsa",
    "numba": "bench",
    "scipy": "bench",
    "pandas": "analysis",
    "xarray": "analysis",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ductjax",
        description="Monte Carlo robustness studies of skid-steer trajectory tracking.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        mod = _module(name)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_fn=mod.main)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from ductjax import jaxsetup

    # The command owns its process: float64 and one CPU device per core, set before the
    # parser imports the command modules (they import JAX but start no backend).
    jaxsetup.configure()
    args = build_parser().parse_args(argv)
    if argv is None:  # this process runs the command: Ctrl-C always ends it with 130
        _interrupt.guard(_interrupted_message(args.command))
    import warnings

    from ductjax import cache

    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", RuntimeWarning)
        cache.enable()  # a command's programs are compiled once per machine, not once per run
    for w in said:  # one plain line, not a warning with its source line
        print(f"ductjax: warning: {w.message}", file=sys.stderr)
    try:
        return args._fn(args)
    except StudyError as exc:
        print(f"ductjax: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # The machine's state (a full disk, a read-only file system, a file where a folder
        # should be), not a bug: one line, like a bad study.
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"ductjax: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except (RuntimeError, MemoryError) as exc:
        # XLA's RESOURCE_EXHAUSTED (jax.errors.JaxRuntimeError, a RuntimeError) or numpy's
        # MemoryError: a study larger than its estimate said, not a bug (docs/model.md §9)
        if not isinstance(exc, MemoryError) and "RESOURCE_EXHAUSTED" not in str(exc):
            raise
        from ductjax import budget

        print(f"ductjax: error: {budget.out_of_memory_message(args, exc)}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = _EXTRA_OF.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(
            f"ductjax: error: {args.command} needs the optional package {exc.name}: "
            f"pip install 'ductjax[{extra}]'",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        message = _interrupted_message(args.command)
        if argv is None:  # the process's own command: end it now (commands/_interrupt.py)
            _interrupt.leave()
        print(message, file=sys.stderr)
        return 130


#: The commands that continue from where an interrupted run of theirs stopped (committed
#: chunks of ``run``, the journal units of the long analyses: docs/results-format.md); the
#: others start again.
RESUMABLE = frozenset({"run", "worst-case", "margin", "tune", "gsa", "rare"})


def _interrupted_message(command: str) -> str:
    if command in RESUMABLE:
        return "ductjax: interrupted; rerun the same command to resume"
    return f"ductjax: interrupted; {command} wrote nothing: rerun the same command to start again"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
