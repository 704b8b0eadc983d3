"""The robustness margins of ``ductjax margin``: the largest scaling alpha of the study's uncertainty box (about the
nominal plant) at which each controller's worst case still meets each requirement, for the
whole box and for the three most influential parameters alone. The algorithm is in
:mod:`ductjax.analysis.worstcase` (docs/model.md, "Worst case and margins").

Output: ``/margin/<controller>/<metric>/`` (a formula requirement: ``<name>/``, the worst
case's rho against 0) with attrs ``limit``, ``alpha_lo``, ``alpha_hi``
(absent when alpha = 1 meets the requirement: ``meets_at_study_box``), ``value_hi``, a
subgroup ``params`` (the worst plant at alpha_hi) and ``per_parameter/<name>/`` with the same
layout for the box where only that parameter is uncertain.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ductjax.base.progress import Progress
from ductjax.model.config import StudyConfig
from ductjax.store.journal import Journal

__all__ = ["N_PER_PARAMETER", "run_margins"]

#: Per-parameter margins are computed for this many of the most influential parameters.
N_PER_PARAMETER = 3


def run_margins(
    config: StudyConfig,
    ctrls: tuple[str, ...],
    reqs: dict[str, float],
    *,
    samples: dict[str, np.ndarray],
    metrics: dict[str, dict[str, np.ndarray]],
    extra: dict[str, Any],
    n_parameters: int = N_PER_PARAMETER,
    progress: Progress | None = None,
    journal: Journal | None = None,
) -> tuple[dict, dict, dict, dict]:
    """The margin of each controller of ``ctrls`` for each requirement ``reqs`` (metric ->
    limit; a formula requirement's name -> 0, the rho it must stay above), for the whole box
    and for each of the ``n_parameters`` most influential parameters alone.

    ``samples``, ``metrics`` and ``extra`` are those of the study's results file (empty where
    it has none): the Monte Carlo samples seed the search, a stored ``/worst_case`` of the
    same metric (``/worst_case/<controller>/requirements/<name>`` of a formula) is a start,
    and ``/gsa`` ranks the parameters (else the gradient at alpha = 1).

    With a ``journal``, every bisection step commits its search (:func:`ductjax.analysis.worstcase.margin`,
    units ``<controller>.<metric>.box.*`` and ``<controller>.<metric>.only.<parameter>.*``),
    and a rerun continues from the last one, bitwise.

    Returns:
        (rows: controller -> metric -> Margin, per: controller -> metric -> parameter ->
        Margin, ranking: controller -> what ranked the parameters, trees: controller ->
        metric -> the ``/margin`` tree).
    """
    from ductjax.analysis import worstcase as W

    box = W.support_box(config)
    n = config.worst_case.margin_starts
    rows: dict[str, dict[str, Any]] = {}
    per: dict[str, dict[str, dict[str, Any]]] = {}
    ranking: dict[str, str] = {}
    trees: dict[str, Any] = {}
    for c in ctrls:
        rows[c], per[c], trees[c] = {}, {}, {}
        old = extra.get("worst_case", {}).get(c)
        for metric, limit in reqs.items():
            sign = W.sign_of(config, metric)
            values = W.sample_objective(metrics.get(c), metric, sign)
            mc_u = W.mc_starts(samples, values, box, n=n)
            seeds = []
            held = old if sign > 0 else (old or {}).get("requirements", {}).get(metric)
            key = "metric" if sign > 0 else "requirement"
            if held is not None and held.get("attrs", {}).get(key) == metric:
                seeds = [np.array([held["params"]["attrs"][k] for k in box.names], float)]
            m = W.margin(
                config,
                c,
                metric,
                limit=limit,
                box=box,
                mc_u=mc_u,
                seeds=seeds,
                progress=progress,
                journal=journal,
                unit=W.unit_name(c, metric, "box"),
            )
            rows[c][metric] = m
            names, ranking[c] = W.influence_ranking(
                box, extra.get("gsa", {}).get(c), m.at_one.grad_u
            )
            per[c][metric] = {}
            for p in names[:n_parameters]:
                per[c][metric][p] = W.margin(
                    config,
                    c,
                    metric,
                    limit=limit,
                    box=box.only(p),
                    mc_u=mc_u,
                    seeds=[m.at_one.x],
                    progress=progress,
                    what=f"{c} {metric} {p} only",
                    journal=journal,
                    unit=W.unit_name(c, metric, "only", p),
                )
            tree = m.tree()
            tree["attrs"]["per_parameter_ranking"] = ranking[c]
            tree["per_parameter"] = {p: pm.tree() for p, pm in per[c][metric].items()}
            trees[c][metric] = tree
    return rows, per, ranking, trees
