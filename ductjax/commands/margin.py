"""``ductjax margin STUDY.toml``: the largest scaling of the uncertainty box at which each
controller's worst case still meets each requirement (:mod:`ductjax.margin`), written to
``/margin/<controller>/<metric>/``."""

from __future__ import annotations

import argparse
from typing import Any

from ductjax.config import StudyError

__all__ = ["requirements_of", "format_margins", "main"]


def requirements_of(args: Any, config: Any) -> dict[str, float]:
    """metric -> limit to bracket: ``--metric``/``--limit`` when given, else every
    ``[requirements]`` entry.

    Raises:
        StudyError: no limit to use.
    """
    from ductjax.worstcase import requirement_limits

    limits = requirement_limits(config)
    if args.limit is not None:
        metric = args.metric or (next(iter(limits)) if limits else "pos_max")
        return {metric: float(args.limit)}
    if args.metric is not None:
        if args.metric not in limits:
            raise StudyError(f"--metric: no [requirements] limit for {args.metric!r}; give --limit")
        return {args.metric: limits[args.metric]}
    if not limits:
        raise StudyError(
            "[requirements]: the study has no requirement; give --limit (and --metric)"
        )
    return limits


def _fmt(m: Any) -> str:
    if m.alpha_hi is None:
        return "meets at 1 (>= 1)"
    return f"[{m.alpha_lo:.3f}, {m.alpha_hi:.3f}]"


def format_margins(
    rows: dict[str, dict[str, Any]],
    per: dict[str, dict[str, dict[str, Any]]],
    ranking: dict[str, str],
) -> str:
    """One table: controller x requirement -> the bracket of alpha; then per parameter."""
    reqs = list(next(iter(rows.values())))
    lines = [
        "margin alpha (scaling of the uncertainty box about the nominal plant)",
        f"{'controller':18s}"
        + "".join(f"{f'{k} <= {rows[next(iter(rows))][k].limit:g}':>24s}" for k in reqs),
    ]
    for c, ms in rows.items():
        lines.append(f"{c:18s}" + "".join(f"{_fmt(ms[k]):>24s}" for k in reqs))
    for c, by_req in per.items():
        for k, by_p in by_req.items():
            if not by_p:
                continue
            lines.append(f"{c}, {k}, one parameter uncertain at a time (ranked by {ranking[c]}):")
            for p, m in by_p.items():
                lines.append(f"  {p:15s} {_fmt(m):>24s}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from ductjax import budget, store
    from ductjax.commands.worst_case import check_args, command_inputs, open_journal
    from ductjax.config import load_study
    from ductjax.margin import run_margins
    from ductjax.progress import Progress

    if args.parameters < 0:
        raise StudyError(f"--parameters: must be >= 0, got {args.parameters!r}")
    config = load_study(args.study)
    ctrls, reqs = check_args(args, config), requirements_of(args, config)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)
    with store.analysis(config, args.out, args.study, group="margin") as job:
        samples, metrics, extra = command_inputs(job)
        journal = open_journal(
            job,
            {"controllers": ctrls, "requirements": reqs, "parameters": args.parameters},
            {
                "samples": samples,
                "metrics": metrics,
                "seeds": {g: extra.get(g, {}) for g in ("worst_case", "gsa")},
            },
        )
        with Progress("margin", quiet=args.quiet) as prog:
            rows, per, ranking, trees = run_margins(
                config,
                ctrls,
                reqs,
                samples,
                metrics,
                extra,
                args.parameters,
                prog,
                journal=journal,
            )
        job.write(trees)
    print(format_margins(rows, per, ranking))
    print(f"wrote /margin to {job.target}")
    return 0
