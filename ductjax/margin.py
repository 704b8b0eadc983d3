"""``ductjax margin``: the largest scaling alpha of the study's uncertainty box (about the
nominal plant) at which each controller's worst case still meets each requirement, for the
whole box and for the three most influential parameters alone. The algorithm is in
:mod:`ductjax.worstcase` (docs/model.md, "Worst case and margins").

Output: ``/margin/<controller>/<metric>/`` with attrs ``limit``, ``alpha_lo``, ``alpha_hi``
(absent when alpha = 1 meets the requirement: ``meets_at_study_box``), ``value_hi``, a
subgroup ``params`` (the worst plant at alpha_hi) and ``per_parameter/<name>/`` with the same
layout for the box where only that parameter is uncertain.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ductjax.config import StudyError
from ductjax.progress import Progress

__all__ = ["HELP", "N_PER_PARAMETER", "requirements_of", "format_margins", "add_arguments", "main"]

HELP = "robustness margin: largest scaling of the uncertainty box that meets each requirement"

#: Per-parameter margins are computed for this many of the most influential parameters.
N_PER_PARAMETER = 3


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


def add_arguments(p: Any) -> None:
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--controller", help="only this controller (default: every one)")
    p.add_argument("--metric", help="only this requirement's metric")
    p.add_argument(
        "--limit", type=float, help="the limit of --metric (default: its [requirements] value)"
    )
    p.add_argument(
        "--parameters",
        type=int,
        default=N_PER_PARAMETER,
        metavar="N",
        help=f"per-parameter margins for the N most influential parameters "
        f"(default {N_PER_PARAMETER}; 0: none)",
    )
    from ductjax.sensitivity import add_target_arguments

    add_target_arguments(p)


def main(args: Any) -> int:
    from ductjax import sensitivity as sens
    from ductjax import store
    from ductjax import worstcase as W

    if args.parameters < 0:
        raise StudyError(f"--parameters: must be >= 0, got {args.parameters!r}")
    config, target, ctrls, samples, metrics, extra = W.command_inputs(args)
    reqs = requirements_of(args, config)
    box = W.support_box(config)
    n = config.worst_case.margin_starts
    rows: dict[str, dict[str, Any]] = {}
    per: dict[str, dict[str, dict[str, Any]]] = {}
    ranking: dict[str, str] = {}
    trees: dict[str, Any] = {}
    prog = Progress("margin", quiet=args.quiet)
    for c in ctrls:
        rows[c], per[c], trees[c] = {}, {}, {}
        old = extra.get("worst_case", {}).get(c)
        for metric, limit in reqs.items():
            mc_u = W.mc_starts(samples, metrics.get(c, {}).get(metric), box, n)
            seeds = []
            if old is not None and old.get("attrs", {}).get("metric") == metric:
                seeds = [np.array([old["params"]["attrs"][k] for k in box.names], float)]
            m = W.margin(config, c, metric, limit, box, mc_u, seeds, prog)
            rows[c][metric] = m
            names, ranking[c] = W.influence_ranking(
                box, extra.get("gsa", {}).get(c), m.at_one.grad_u
            )
            per[c][metric] = {}
            for p in names[: args.parameters]:
                per[c][metric][p] = W.margin(
                    config,
                    c,
                    metric,
                    limit,
                    box.only(p),
                    mc_u,
                    [m.at_one.x],
                    prog,
                    f"{c} {metric} {p} only",
                )
            tree = m.tree()
            tree["attrs"]["per_parameter_ranking"] = ranking[c]
            tree["per_parameter"] = {p: pm.tree() for p, pm in per[c][metric].items()}
            trees[c][metric] = tree
    prog.close()
    store.write_group(
        sens.ensure_target(config, target), "margin", W.merged_group(extra, "margin", trees)
    )
    print(format_margins(rows, per, ranking))
    print(f"wrote /margin to {target}")
    return 0
