"""Every command's one-line help and flags, in a module that imports neither JAX nor
matplotlib, so that parsing a command line, ``ductjax --help`` and ``ductjax <command>
--help`` cost no heavy import; a command's own module is imported only to run it.

The same flag means the same on every command that takes it:

- ``STUDY.toml`` (positional) and ``--set SECTION.KEY=VALUE`` (repeatable): the study file,
  and one-off changes to it, applied to the parsed TOML before it is validated
  (:func:`ductjax.model.config.load_study`); the resolved study, changes included, is what the
  results file's ``config`` attribute stores (``run``, ``simulate``).
- ``--out FILE.h5``: the results file written to (default ``results/<name>/<name>.h5``).
- ``--overwrite``: replace an output file that exists (what is replaced is said per command).
- ``--force``: run a study whose estimated size is over the limits (docs/model.md §9).
- ``-q/--quiet``: show no progress; errors are still reported.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from ductjax.base.progress import add_quiet_argument
from ductjax.commands._shared import add_force_argument

__all__ = ["ADD_ARGUMENTS", "HELP", "MARGIN_PARAMETERS", "REPORT_FORMATS", "STUDY_TEMPLATES"]

#: command -> its one-line help, in the order ``ductjax --help`` lists them
HELP: dict[str, str] = {
    "init": "write a commented template study file to start from",
    "simulate": "nominal run of each controller; writes /nominal and Figs. 6-7",
    "run": "Monte Carlo study of every controller on common random numbers",
    "report": "figures and a self-contained report.html from a results file",
    "info": "what a results file holds: study, groups, sample counts, verdicts, provenance",
    "verify": "requirement verdicts (p_fail with exact bounds) of a results file, "
    "without re-simulating",
    "sensitivity": "gradient of the mean metric w.r.t. the gains, elasticities, FD check, "
    "parameter gradients",
    "tune": "robust gradient-based tuning of one controller's gains, judged on held-out samples",
    "gsa": "Sobol first-order and total indices of pos_rms w.r.t. the uncertain parameters (SALib)",
    "worst-case": "gradient worst-case plant of each controller in the uncertainty box "
    "(/worst_case)",
    "margin": "robustness margin: largest scaling of the uncertainty box that meets each "
    "requirement",
    "rare": "P(fail) of the requirements by subset simulation, for rare failures (down to 1e-5)",
    "bench": "benchmark the engine against NumPy, scipy and numba ports of the same closed loop",
}

#: ``report --format``'s choices (ductjax.figures.report.FORMATS; a test checks they agree)
REPORT_FORMATS = ("png", "pdf", "svg")
#: ``margin --parameters``' default (ductjax.analysis.margin.N_PER_PARAMETER; a test checks they agree)
MARGIN_PARAMETERS = 3
#: ``init --path``'s choices: the reference paths that need no further key (docs/model.md)
STUDY_TEMPLATES = ("paper_sine", "duct_route")


class _Deprecated(argparse.Action):
    """An old flag name that still works for one release: it stores into the new flag's
    ``dest`` and says one warning line naming the new one."""

    def __init__(self, option_strings, dest, *, new: str, **kw) -> None:
        super().__init__(option_strings, dest, **kw)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(
            f"ductjax: warning: {parser.prog} {option_string} is deprecated and will be "
            f"removed; use {self.new}",
            file=sys.stderr,
        )
        setattr(namespace, self.dest, values)


def _path_or_suppress(text: str) -> Path | str:
    """``type`` of an optional positional whose default is SUPPRESS: argparse passes the
    default itself through ``type`` when the positional is absent."""
    return text if text == argparse.SUPPRESS else Path(text)


def _study(p: argparse.ArgumentParser, what: str = "study file (TOML)") -> None:
    p.add_argument("study", metavar="STUDY.toml", help=what)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change one key of the study file for this run (repeatable), e.g. "
        "study.n_samples=64, time.horizon=20, requirements.pos_max=0.04; VALUE is TOML "
        "(a bare word is a string); checked like the file. run and simulate store the "
        "resolved study, changes included, in the results file's config",
    )


def _out(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--out", type=Path, metavar="FILE.h5", help=what)


#: --out of a command that adds its group to a study's results file
_ADD_TO = (
    "results file to add the group to, made (root attributes and /samples) if absent "
    "(default: the study's results file, results/<name>/<name>.h5, which must exist)"
)


def _overwrite(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--overwrite", action="store_true", help=what)


def _analysis(p: argparse.ArgumentParser) -> None:
    """The flags of every command that adds its group to a study's results file."""
    _study(p)
    _out(p, _ADD_TO)
    _overwrite(
        p,
        "replace a results file of another study at --out by one of this study (its "
        "samples) before adding the group; without it such a file is refused",
    )
    add_force_argument(p)
    add_quiet_argument(p)


def _controller(p: argparse.ArgumentParser, what: str = "only this controller") -> None:
    p.add_argument(
        "--controller",
        action="append",
        metavar="NAME",
        help=f"{what} (repeatable; default: every controller of the study)",
    )


def _init(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", metavar="STUDY.toml", type=Path, help="the study file to write")
    p.add_argument(
        "--path",
        choices=STUDY_TEMPLATES,
        default="paper_sine",
        help="the reference path: the paper's sine (default) or a duct route of straights "
        "and turns",
    )
    _overwrite(p, "replace STUDY.toml if it exists")
    add_quiet_argument(p)


def _simulate(p: argparse.ArgumentParser) -> None:
    _study(p)
    _out(
        p,
        "results file (default results/<name>/<name>.h5); a results file of the same study "
        "keeps its groups and gets /nominal",
    )
    _overwrite(p, "replace a results file of a different study configuration")
    add_force_argument(p)
    add_quiet_argument(p)


def _run(p: argparse.ArgumentParser) -> None:
    _study(p)
    _out(p, "results file (default results/<name>/<name>.h5)")
    _overwrite(
        p,
        "replace a finished results file (its analysis groups are kept when its samples "
        "and metrics come out bit for bit the same, and otherwise dropped, said in one line)",
    )
    p.add_argument("--no-report", action="store_true", help="skip the report at the end")
    add_force_argument(p)
    add_quiet_argument(p)
    g = p.add_argument_group(
        "several processes or hosts",
        "give all three, or none: then a Slurm (srun) or Open MPI launch is detected, and "
        "otherwise the study runs in one process. See docs/scaling.md.",
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="address of process 0, which runs JAX's coordination service",
    )
    g.add_argument("--num-processes", type=int, metavar="N", help="how many processes in all")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0 to N-1")
    g.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=100,
        metavar="S",
        help="seconds without a heartbeat after which a process counts as dead "
        "and the study stops (default 100)",
    )


def _report(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file", type=Path, metavar="FILE.h5", help="results file (schema ductjax-study/2 or /1)"
    )
    p.add_argument(
        "--report-dir",
        type=Path,
        metavar="DIR",
        help="folder for report.html and the figures (default: the file's folder)",
    )
    p.add_argument(
        "--out",
        dest="report_dir",
        type=Path,
        action=_Deprecated,
        new="--report-dir",
        help=argparse.SUPPRESS,  # the old name of --report-dir, for one release
    )
    p.add_argument(
        "--format", choices=REPORT_FORMATS, default="png", help="figure format (default png)"
    )
    add_quiet_argument(p)


def _info(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.h5", help="results file")
    add_quiet_argument(p)


def _verify(p: argparse.ArgumentParser) -> None:
    _study(p, "study file (TOML) with a [requirements] table")
    p.add_argument(
        "out",
        nargs="?",
        type=_path_or_suppress,
        default=argparse.SUPPRESS,  # absent: leaves --out's value (or None) in place
        metavar="FILE.h5",
        help="the results file to verify; /requirements is written to it "
        "(default: the study's results file)",
    )
    p.add_argument(
        "--out",
        dest="out",
        type=Path,
        action=_Deprecated,
        new="the positional FILE.h5",
        help=argparse.SUPPRESS,  # the old way to name the file, for one release
    )  # its default, None, is out's: no set_defaults, which would reach the positional too
    add_quiet_argument(p)  # verify only reads the file (seconds): nothing to show


def _gsa(p: argparse.ArgumentParser) -> None:
    _analysis(p)
    p.add_argument(
        "--n-base",
        type=int,
        default=64,
        metavar="N",
        help="Saltelli base sample N, a power of 2; each controller runs N (D + 2) "
        "trajectories for D uncertain parameters (default 64)",
    )
    p.add_argument(
        "--metric", default="pos_rms", metavar="NAME", help="metric to analyse (default pos_rms)"
    )


def _worst_case(p: argparse.ArgumentParser) -> None:
    _analysis(p)
    _controller(p, "search only this controller")
    p.add_argument(
        "--metric",
        metavar="NAME",
        help="metric to maximise (default: the first requirement's metric, else pos_max)",
    )


def _margin(p: argparse.ArgumentParser) -> None:
    _analysis(p)
    _controller(p)
    p.add_argument("--metric", metavar="NAME", help="only this requirement's metric")
    p.add_argument(
        "--limit",
        type=float,
        metavar="X",
        help="the limit of --metric (default: its [requirements] value)",
    )
    p.add_argument(
        "--parameters",
        type=int,
        default=MARGIN_PARAMETERS,
        metavar="N",
        help=f"per-parameter margins for the N most influential parameters "
        f"(default {MARGIN_PARAMETERS}; 0: none)",
    )


def _rare(p: argparse.ArgumentParser) -> None:
    _analysis(p)
    _controller(p)


def _bench(p: argparse.ArgumentParser) -> None:
    from ductjax.engine._peers import PEERS  # names only: the ports import their packages when run

    p.add_argument(
        "--batch", type=int, default=1024, metavar="N", help="trajectories per peer (default 1024)"
    )
    p.add_argument(
        "--horizon", type=float, default=10.0, metavar="S", help="seconds simulated (default 10)"
    )
    p.add_argument(
        "--substeps", type=int, default=10, metavar="N", help="RK4 steps per control period (10)"
    )
    p.add_argument(
        "--peers",
        metavar="NAMES",
        default=",".join(PEERS),
        help=f"comma-separated, from {', '.join(PEERS)} (default all; ductjax-f64, "
        "the reference, always runs; a peer whose package is missing is skipped)",
    )
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        metavar="N",
        help="steady runs per peer; the best counts (default 1)",
    )
    p.add_argument(
        "--scipy-trajectories",
        type=int,
        metavar="N",
        default=2,
        help="trajectories solve_ivp runs before scaling to the batch (default 2)",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write the report as JSON")
    add_quiet_argument(p)


#: command -> the function that adds its arguments to its parser
ADD_ARGUMENTS: dict[str, Callable[[argparse.ArgumentParser], None]] = {
    "init": _init,
    "simulate": _simulate,
    "run": _run,
    "report": _report,
    "info": _info,
    "verify": _verify,
    "sensitivity": _analysis,
    "tune": _analysis,
    "gsa": _gsa,
    "worst-case": _worst_case,
    "margin": _margin,
    "rare": _rare,
    "bench": _bench,
}
