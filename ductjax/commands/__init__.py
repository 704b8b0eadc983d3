"""The ``ductjax`` command line: one module per command in this package.

Each command's one-line help and flags are in :mod:`ductjax.commands._flags`, which imports
neither JAX nor matplotlib, so that parsing and ``--help`` cost no heavy import; the command's
module, imported only to run it, defines ``main(args) -> int``. A command loads and
validates the study (a bad study exits with status 2 before anything is written), calls the analysis modules, which compute and return data, and writes
what they return: the group, the printed table, the figures. An analysis command computes and
writes its group inside :func:`ductjax.store.analysis`, the one writer (the study's lock held
throughout, the file chosen by :func:`ductjax.store.target_file`). Heavy imports stay inside
``main``.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import sys
from collections.abc import Sequence
from typing import Any

from ductjax.commands import _flags, _interrupt

__all__ = ["COMMANDS", "build_parser", "load_views", "main"]

#: command name -> its module in this package, in the order ``ductjax --help`` lists them
COMMANDS: dict[str, str] = {
    "init": "init",
    "simulate": "simulate",
    "run": "run",
    "report": "report",
    "info": "info",
    "verify": "verify",
    "sensitivity": "sensitivity",
    "tune": "tune",
    "gsa": "gsa",
    "worst-case": "worst_case",
    "margin": "margin",
    "rare": "rare",
    "bench": "bench",
}

#: The commands that only read or write a file of their own: no JAX setup, no compilation
#: cache, and their modules import neither JAX nor matplotlib.
LIGHT = frozenset({"init", "info"})

#: The commands that read a results file and compute with NumPy and scipy alone: JAX is set up
#: only if something imports it (a study's "module:attribute" controller is checked by tracing
#: it), right after its import (ductjax.base.lazyjax)
READERS = frozenset({"verify"})


def _module(name: str):
    return importlib.import_module(f"ductjax.commands.{_commands()[name]}")


def _commands() -> dict[str, str]:
    """:data:`COMMANDS` and, after them, every other public module of this package: a new
    command is one module here with ``HELP`` (its one-line help), ``add_arguments(parser)``
    and ``main(args) -> int`` (docs/architecture.md, "Where a new piece goes"). The built-in
    commands' flags are in :mod:`ductjax.commands._flags`, so that ``--help`` imports none of
    their modules; a new one's module is imported to read its flags."""
    import pkgutil

    known = set(COMMANDS.values())
    found = {
        m.name.replace("_", "-"): m.name
        for m in pkgutil.iter_modules(__path__)
        if not m.name.startswith("_") and m.name not in known
    }
    return COMMANDS | dict(sorted(found.items()))


def load_views() -> None:
    """Import the commands that are not built-ins, so that a view one registers
    (:func:`ductjax.figures.views.register`) is on every report; the built-in views are
    :mod:`ductjax.figures.views`' own."""
    for module in set(_commands().values()) - set(COMMANDS.values()):
        importlib.import_module(f"ductjax.commands.{module}")


def _help_and_flags(name: str) -> tuple[str, Any]:
    """(one-line help, add_arguments) of command ``name``."""
    if name in _flags.HELP:
        return _flags.HELP[name], _flags.ADD_ARGUMENTS[name]
    module = _module(name)
    return module.HELP, module.add_arguments


#: optional package -> the extra that installs it
_EXTRA_OF = {
    "optax": "tuning",
    "SALib": "gsa",
    "numba": "bench",
    "scipy": "bench",
    "pandas": "analysis",
    "xarray": "analysis",
}


def _did_you_mean(word: str, choices: Sequence[str]) -> str:
    """The hint " (did you mean X?)" for the closest of ``choices``, or ""."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


class _Parser(argparse.ArgumentParser):
    """argparse with the errors of its own subcommand: a command's unknown flag is reported
    with that command's usage (argparse leaves unknown flags to the top-level parser, which
    prints its own), and an unknown command, choice or flag names the closest one
    ("did you mean ..."; argparse 3.11 has no such hint)."""

    def parse_known_args(self, args=None, namespace=None):
        ns, extras = super().parse_known_args(args, namespace)
        if extras and self._is_command():
            self.error("unrecognized arguments: " + " ".join(extras) + self._hint(extras))
        return ns, extras

    def _is_command(self) -> bool:
        return self.prog != "ductjax"

    def _hint(self, extras: Sequence[str]) -> str:
        flags = [s for s in self._option_string_actions if s.startswith("--")]
        for e in extras:
            if e.startswith("--"):
                hint = _did_you_mean(e.split("=", 1)[0], flags)
                if hint:
                    return hint
        return ""

    def error(self, message: str):
        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if m:
            message += _did_you_mean(m[1], re.findall(r"'([^']*)'", m[2]))
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command, built from :mod:`ductjax.commands._flags` without
    importing any command's module (nor JAX)."""
    from ductjax import __version__

    parser = _Parser(
        prog="ductjax",
        description="Monte Carlo robustness studies of skid-steer trajectory tracking.",
    )
    parser.add_argument("--version", action="version", version=f"ductjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _commands():
        text, add_arguments = _help_and_flags(name)
        add_arguments(sub.add_parser(name, help=text, description=text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    if argv is None and "_ARGCOMPLETE" in os.environ:  # a shell asks for tab completions
        _complete(parser)
    args = parser.parse_args(argv)
    if argv is None:  # this process runs the command: Ctrl-C always ends it with 130
        _interrupt.guard(_interrupted_message(args.command))
    if args.command in READERS:
        from ductjax.base import lazyjax

        lazyjax.when_imported(_set_up_jax)
    elif args.command not in LIGHT:
        _set_up_jax()
    if getattr(args, "set", None):  # the study file with its --set changes (ductjax.model.config)
        from ductjax.model.config import StudyPath

        args.study = StudyPath(args.study, overrides=args.set)
    try:
        return _module(args.command).main(args)
    except Exception as exc:
        said = _one_line(args, exc)
        if said is None:
            raise
        print(f"ductjax: error: {said}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        message = _interrupted_message(args.command)
        if argv is None:  # the process's own command: end it now (commands/_interrupt.py)
            _interrupt.leave()
        print(message, file=sys.stderr)
        return 130


def _complete(parser: argparse.ArgumentParser) -> None:
    """Print the shell's completions and exit, with argcomplete (the ``completion`` extra;
    ``eval "$(register-python-argcomplete ductjax)"`` in the shell's rc file); without it,
    return and parse as usual."""
    try:
        import argcomplete
    except ModuleNotFoundError:
        return
    argcomplete.autocomplete(parser)


def _set_up_jax() -> None:
    """float64 and one CPU device per core (the command owns its process), set before any
    JAX computation; then the persistent compilation cache."""
    import warnings

    from ductjax.base import cache, jaxsetup

    jaxsetup.configure()
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", RuntimeWarning)
        cache.enable()  # a command's programs are compiled once per machine, not once per run
    for w in said:  # one plain line, not a warning with its source line
        print(f"ductjax: warning: {w.message}", file=sys.stderr)


def _one_line(args: argparse.Namespace, exc: Exception) -> str | None:
    """The one line a failed command says (exit status 2), or None for a bug (raised)."""
    config = sys.modules.get("ductjax.model.config")  # not imported: the error is no StudyError
    if config is not None and isinstance(exc, config.StudyError):
        return str(exc)
    if isinstance(exc, OSError):
        # The machine's state (a full disk, a read-only file system, a file where a folder
        # should be), not a bug: one line, like a bad study.
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or exc}"
    if isinstance(exc, (RuntimeError, MemoryError)):
        # XLA's RESOURCE_EXHAUSTED (jax.errors.JaxRuntimeError, a RuntimeError) or numpy's
        # MemoryError: a study larger than its estimate said, not a bug (docs/model.md §9)
        if not isinstance(exc, MemoryError) and "RESOURCE_EXHAUSTED" not in str(exc):
            return None
        from ductjax.engine import budget

        return budget.out_of_memory_message(args, exc)
    if isinstance(exc, ModuleNotFoundError):
        extra = _EXTRA_OF.get((exc.name or "").split(".")[0])
        if extra is None:
            return None
        return (
            f"{args.command} needs the optional package {exc.name}: pip install 'ductjax[{extra}]'"
        )
    return None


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
