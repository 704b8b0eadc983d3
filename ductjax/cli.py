"""The ``ductjax`` command line. Each subcommand parses its arguments, loads and validates the
study (a bad study exits with status 2 before anything is written) and calls the library."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from ductjax.config import StudyError
from ductjax.progress import add_quiet_argument

__all__ = ["main", "format_metrics_table", "format_summary"]


def _fmt(v: float) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def format_metrics_table(columns: dict[str, dict[str, float]]) -> str:
    """Metrics side by side: one row per metric, one column per controller."""
    from ductjax.metrics import METRIC_NAMES, METRIC_UNITS

    names = list(columns)
    w0 = max(len(m) + len(METRIC_UNITS[m]) + 3 for m in METRIC_NAMES)
    w = max(14, *(len(n) + 2 for n in names))
    lines = ["metric".ljust(w0) + "".join(n.rjust(w) for n in names)]
    for m in METRIC_NAMES:
        label = f"{m} [{METRIC_UNITS[m]}]" if METRIC_UNITS[m] else m
        lines.append(
            label.ljust(w0)
            + "".join(
                _fmt(float(columns[n][m]) if m != "status" else int(columns[n][m])).rjust(w)
                for n in names
            )
        )
    if len(names) == 2 and "pos_rms" in columns[names[0]]:
        a, b = (float(columns[n]["pos_rms"]) for n in names)
        lines.append(f"pos_rms ratio {names[1]}/{names[0]}: {b / a:.3f}")
    return "\n".join(lines)


def format_summary(results) -> str:
    """The study summary: per controller mean [95% CI], p50, p95; then each controller's
    paired comparison with the baseline (the first of the study's controllers)."""
    from ductjax.metrics import STATUS_OK
    from ductjax.study import SUMMARY_METRICS
    from ductjax.verdicts import format_verdicts

    # The verdicts open the summary: "does it meet the requirements" comes first.
    out = [format_verdicts(results.requirements)] if results.requirements else []
    if "stop_reason" in results.attrs:  # a [study] stop_when study that stopped early
        out.append(str(results.attrs["stop_reason"]))
    for c in results.in_order(results.summary):
        ms = results.summary[c]
        n_ok = next(iter(ms.values()))["n_ok"] if ms else 0
        out.append(f"{c}  (n_ok = {n_ok} of {results.attrs['n_samples']})")
        out.append(f"  {'metric':12s} {'mean':>11s} {'95% CI':>25s} {'p50':>11s} {'p95':>11s}")
        for m in SUMMARY_METRICS:
            s = ms[m]
            ci = f"[{s['ci95_lo']:.4g}, {s['ci95_hi']:.4g}]"
            out.append(f"  {m:12s} {s['mean']:11.4g} {ci:>25s} {s['p50']:11.4g} {s['p95']:11.4g}")
    base = results.controllers[0] if results.controllers else ""
    for c in [c for c in results.controllers[1:] if c in results.paired]:
        out.append(f"paired: {base} − {c} per sample (common random numbers); wins: {c} lower")
        out.append(f"  {'metric':12s} {'mean diff':>11s} {'95% CI':>25s} {'wins':>9s}")
        for m in SUMMARY_METRICS:
            s = results.paired[c][m]
            ci = f"[{s['ci95_lo']:.4g}, {s['ci95_hi']:.4g}]"
            out.append(f"  {m:12s} {s['mean']:11.4g} {ci:>25s} {100 * s['win_rate']:8.1f}%")
    n = results.attrs["n_samples"]
    for c in results.in_order(results.metrics):
        ms = results.metrics[c]
        status = ms["status"]
        bad = int((status != STATUS_OK).sum())
        out.append(
            f"{c}: {bad} of {n} samples not ok "
            f"({int((status == 1).sum())} non-finite, {int((status == 2).sum())} diverged)"
        )
    return "\n".join(out)


# ----------------------------------------------------------------------------------------


def _simulate(args) -> int:
    from ductjax.config import load_study
    from ductjax.plots import nominal_figures, use_study
    from ductjax.study import simulate

    config = load_study(args.study)
    out, nominal = simulate(config, args.out, overwrite=args.overwrite, force=args.force)
    use_study(config)
    figs = nominal_figures({c: sig for c, (_, sig) in nominal.items()}, out.parent)
    print(
        f"study {config.name}: nominal run, {config.time.horizon:g} s, "
        f"dt = {config.time.control_dt:g} s, {config.time.substeps} RK4 substeps"
    )
    print(format_metrics_table({c: m for c, (m, _) in nominal.items()}))
    print(f"wrote {out}")
    for f in figs:
        print(f"wrote {f}")
    return 0


_FORCE_HELP = (
    "run a study whose estimated memory, disk or run time is over the limits (docs/model.md §9)"
)


def _simulate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study file (TOML)")
    p.add_argument(
        "--out",
        type=Path,
        help="results file (default results/<name>/<name>.h5); "
        "a results file of the same study keeps its groups and gets /nominal",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a results file of a different study configuration",
    )
    p.add_argument("--force", action="store_true", help=_FORCE_HELP)


def _run(args) -> int:
    from ductjax import budget, distributed
    from ductjax.config import load_study
    from ductjax.study import run_study

    config = load_study(args.study)  # a bad study exits 2 before any process connects
    budget.check(config, force=args.force, out=args.out or config.default_out())
    # Before any JAX computation: jax.distributed must see the backend start.
    distributed.initialize(
        args.coordinator,
        args.num_processes,
        args.process_id,
        heartbeat_timeout_s=args.heartbeat_timeout,
    )
    import jax

    report = not args.no_report and _plugin("report") is not None
    if report and not args.overwrite and jax.process_count() == 1:
        # A finished study whose report was interrupted (Ctrl-C, a kill): finish the report.
        from ductjax.report import report_is_current
        from ductjax.store import existing_config, has_metrics

        out = args.out if args.out is not None else config.default_out()
        done = existing_config(out)
        if (
            done is not None
            and done.fingerprint() == config.fingerprint()
            and has_metrics(out)
            and not report_is_current(out)
        ):
            return _summary_and_report(config, out, report)
    out = run_study(
        config, args.out, overwrite=args.overwrite, force=args.force, progress=not args.quiet
    )
    if jax.process_index() != 0:
        print(
            f"ductjax: process {jax.process_index()} of {jax.process_count()}: share "
            f"computed; process 0 wrote {out}",
            file=sys.stderr,
        )
        return 0
    return _summary_and_report(config, out, report)


def _summary_and_report(config, out: Path, report: bool) -> int:
    """Print the summary of the finished study ``out`` and write its report."""
    from ductjax.store import open_results

    results = open_results(out)
    print(
        f"study {config.name}: {int(results.attrs['n_samples'])} samples × "
        f"{len(config.study.controllers)} controllers, "
        f"wall time {results.attrs['wall_time_s']:.1f} s"
    )
    print(format_summary(results))
    print(f"wrote {out}")
    if report:
        from ductjax.report import write_report

        page = write_report(results, out.parent)
        print(f"wrote {page}")
    return 0


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", type=Path, help="results file (default results/<name>/<name>.h5)")
    p.add_argument("--overwrite", action="store_true", help="replace a finished results file")
    p.add_argument("--no-report", action="store_true", help="skip the report at the end")
    p.add_argument("--force", action="store_true", help=_FORCE_HELP)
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


#: name -> (help, add_arguments(parser), run(args) -> exit status)
COMMANDS: dict[str, tuple[str, Callable, Callable]] = {
    "simulate": (
        "nominal run of each controller; writes /nominal and Figs. 6-7",
        _simulate_args,
        _simulate,
    ),
    "run": ("Monte Carlo study of every controller on common random numbers", _run_args, _run),
}

#: Commands that live in their own module, which defines ``HELP``, ``add_arguments(parser)``
#: and ``main(args) -> int`` and keeps its heavy imports inside ``main``.
PLUGINS: dict[str, str] = {
    "sensitivity": "ductjax.sensitivity",
    "tune": "ductjax.tuning",
    "report": "ductjax.report",
    "bench": "ductjax.bench",
    "gsa": "ductjax.gsa",
    "verify": "ductjax.verify",
    "worst-case": "ductjax.worstcase",
    "margin": "ductjax.margin",
    "rare": "ductjax.rare",
}


def _plugin(name: str):
    import importlib
    import importlib.util

    if importlib.util.find_spec(PLUGINS[name]) is None:
        return None
    return importlib.import_module(PLUGINS[name])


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
    for name, (help_, add_args, fn) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        add_args(p)
        p.set_defaults(_fn=fn)
    for name in PLUGINS:
        mod = _plugin(name)
        if mod is None:
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_fn=mod.main)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from ductjax import jaxsetup

    # The command owns its process: float64 and one CPU device per core, set before the
    # parser imports the plugin modules (they import JAX but start no backend).
    jaxsetup.configure()
    args = build_parser().parse_args(argv)
    from ductjax import cache

    cache.enable()  # a command's programs are compiled once per machine, not once per run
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
        print("ductjax: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
