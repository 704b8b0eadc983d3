"""The views of the robustness analyses: the subset simulation (``/rare``), the worst-case
search (``/worst_case``) and the robustness margins (``/margin``), docs/model.md §13."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ductjax.figures.views import FigureSpec, Finding, View, register
from ductjax.figures.views._format import (
    count,
    display_unit,
    esc,
    groups,
    headed,
    num,
    param_unit,
    qty,
    section,
    shown,
    swatch,
    table,
)
from ductjax.figures.views._format import metric_unit as _unit


def _param_head(p: str) -> str:
    return headed(p, param_unit(p))


def _param_value(p: str, v: Any) -> str:
    return shown(v, param_unit(p))


def _metric_value(m: str, v: Any) -> str:
    return shown(v, _unit(m))


def _metric_head(m: str, what: str = "") -> str:
    return headed(f"{what} {m}".strip(), _unit(m))


# ----------------------------------------------------------------------------------------
# /rare


def _rare_figures(tree, results) -> list[FigureSpec]:
    """P(fail) against the limit from /rare, with plain Monte Carlo where the file has it.

    The limit state is g = max_r metric_r / limit_r − 1, so P(g > x) is P(fail) when every
    limit is scaled by 1 + x: with one requirement the x axis is that requirement's limit,
    with several it is the factor on every limit (docs/model.md, "Rare failures")."""
    from ductjax.engine.verdicts import ALL, clopper_pearson, margins
    from ductjax.figures import plots

    a = tree.get("attrs", {})
    names = [str(r) for r in a.get("requirements", [])]
    lims = [float(v) for v in np.atleast_1d(a.get("limits", []))]
    conf = float(a.get("confidence", 0.95))
    if not names or len(lims) != len(names):
        return []
    one = len(names) == 1
    scale = lims[0] if one else 1.0
    curves = {}
    for c in [str(c) for c in a.get("controllers", [])]:
        g = tree.get(c)
        if not g or "curve_g" not in g:
            continue
        ga = g["attrs"]
        d = {
            "x": scale * (1 + np.asarray(g["curve_g"], float)),
            "p": np.asarray(g["curve_p"], float),
            "p_fail": float(ga["p_fail"]),
            "lo": float(ga["p_fail_lo"]),
            "hi": float(ga["p_fail_hi"]),
            "converged": bool(ga.get("converged", True)),
        }
        ms = results.metrics.get(c, {})
        if "status" in ms and all(r in ms for r in names):
            mg = np.sort(margins(ms, tuple(zip(names, lims)))[ALL])
            x = np.linspace(
                min(d["x"].min() / scale - 1, mg[0]),
                max(mg[np.isfinite(mg)].max(), d["x"].max() / scale - 1),
                300,
            )
            k = len(mg) - np.searchsorted(mg, x, side="right")
            lo, hi = clopper_pearson(k, len(mg), conf)
            d |= {"mc_x": scale * (1 + x), "mc_p": k / len(mg), "mc_lo": lo, "mc_hi": hi}
        curves[c] = d
    if not curves:
        return []
    xlabel = f"limit on {names[0]}" if one else f"factor on every limit ({', '.join(names)})"
    return [
        FigureSpec(
            "rare_p_fail",
            f"P(fail) against the requirement limit by subset simulation (p0 = {a.get('p0')}, "
            f"{a.get('n_per_level')} samples per level; solid: the curve read from the levels' "
            "samples; marker: p_fail at the study's limit with its lognormal "
            f"{100 * conf:g}% interval) and plain Monte Carlo where the file has it (dashed, "
            "shaded: its exact Clopper–Pearson band).",
            lambda: plots.plot_rare_p_fail_curve(curves, xlabel, scale, confidence=conf),
            wide=True,
        )
    ]


def _rare_section(tree, results, figs) -> str:
    a = tree.get("attrs", {})
    names = [str(r) for r in a.get("requirements", [])]
    lims = [float(v) for v in np.atleast_1d(a.get("limits", []))]
    rows = []
    for c, g in groups(tree).items():
        ga = g.get("attrs", {})
        if "p_fail" not in ga:
            continue
        rows.append(
            [
                swatch(c),
                f"{num(ga['p_fail'])} [{num(ga.get('p_fail_lo'))}, {num(ga.get('p_fail_hi'))}]",
                num(ga.get("cov")),
                count(ga.get("n_simulations")),
                "yes" if bool(ga.get("converged", True)) else "no: an upper bound only",
            ]
        )
    if not rows:
        return ""
    reqs = ", ".join(f"{esc(r)} ≤ {qty(x, _unit(r))}" for r, x in zip(names, lims))
    conf = float(a.get("confidence", 0.95))
    return section(
        "Rare failures (subset simulation)",
        f'<p class="note">P(fail) of the requirements ({reqs}) estimated level by level, with '
        f"its lognormal {100 * conf:g}% interval and coefficient of variation.</p>",
        table(
            ["controller", f"P(fail) [{100 * conf:g}% interval]", "c.o.v.", "runs", "converged"],
            rows,
            id="rare",
        ),
        figs=figs,
    )


register(
    View(
        "rare",
        "Rare failures",
        figures=_rare_figures,
        section=_rare_section,
        holds="the subset simulation (/rare)",
        order=15,
    )
)


# ----------------------------------------------------------------------------------------
# /worst_case


def _wc_groups(tree) -> dict[str, dict]:
    return {c: g for c, g in groups(tree).items() if "attrs" in g}


def _worst_case_figures(tree, results) -> list[FigureSpec]:
    """The worst-case trajectories (``/worst_case/<c>/signals``, docs/model.md §13) against
    the nominal run; none when no controller's group stores its signals."""
    from ductjax.figures import plots

    worst = {
        c: g["signals"] for c, g in groups(tree).items() if isinstance(g.get("signals"), Mapping)
    }
    if not worst:
        return []
    nominal = {c: results.nominal[c]["signals"] for c in worst if c in results.nominal}
    metric = next(str(g["attrs"].get("metric", "")) for c, g in groups(tree).items() if c in worst)
    return [
        FigureSpec(
            "worst_case_trajectories",
            f"Each controller at the worst plant of its {metric} search (dashed) against its "
            "nominal run (solid): position error e_pos(t) and the path in the plane. The worst "
            "plant's run uses the first of the search's shared disturbance draws.",
            lambda: plots.plot_worst_case_runs(nominal, worst),
            wide=True,
        )
    ]


def _worst_case_section(tree, results, figs) -> str:
    """One column per controller (the table stays narrow however many parameters are
    uncertain): the metric at the worst plant, the largest Monte Carlo sample, the cost,
    the faces of the box and the worst plant, then the cross-evaluation."""
    wc = _wc_groups(tree)
    if not wc:
        return ""
    ctrls = list(wc)
    params = list(
        dict.fromkeys(p for g in wc.values() for p in g.get("params", {}).get("attrs", {}))
    )
    metrics = {str(g["attrs"].get("metric", "")) for g in wc.values()}
    m = metrics.pop() if len(metrics) == 1 else ""

    def attr(c: str, k: str) -> Any:
        return wc[c]["attrs"].get(k, "")

    rows = [
        ["metric", *(esc(attr(c, "metric")) for c in ctrls)],
        [
            _metric_head(m, "worst") if m else "worst value",
            *(_metric_value(str(attr(c, "metric")), attr(c, "value")) for c in ctrls),
        ],
        [
            _metric_head(m, "largest Monte Carlo") if m else "largest Monte Carlo",
            *(_metric_value(str(attr(c, "metric")), attr(c, "mc_max")) for c in ctrls),
        ],
        ["cost [forward runs]", *(count(attr(c, "n_simulations")) for c in ctrls)],
        ["on the box faces", *(esc(attr(c, "faces")) for c in ctrls)],
    ]
    rows += [
        [
            _param_head(p),
            *(_param_value(p, wc[c].get("params", {}).get("attrs", {}).get(p, "")) for c in ctrls),
        ]
        for p in params
    ]
    cross = [
        [swatch(c)]
        + [
            _metric_value(
                str(attr(c, "metric")), wc[c].get("cross", {}).get("attrs", {}).get(w, "")
            )
            for w in ctrls
        ]
        for c in ctrls
    ]
    unit = display_unit(_unit(m))[0] if m else ""
    return section(
        "Worst case",
        '<p class="note">The worst plant of each controller in the uncertainty box, found by '
        "projected gradient ascent: the metric there (forward engine, worst of the shared "
        "disturbance draws), the largest among the Monte Carlo samples, the search's cost in "
        "forward-run equivalents (a gradient counts as its measured cost), the box faces it "
        "sits on, and the worst plant's parameters.</p>",
        table(["", *(swatch(c) for c in ctrls)], rows, id="worst_case", keys=(1,)),
        f'<p class="note">Each controller (row) at every controller\'s worst plant (column)'
        f"{f' [{esc(unit)}]' if unit else ''}.</p>",
        table(
            ["controller \\ worst plant of", *(swatch(w) for w in ctrls)],
            cross,
            id="worst_case_cross",
        ),
        figs=figs,
    )


def _worst_case_findings(tree, results) -> list[Finding]:
    from ductjax.figures.plots import label_of

    wc = _wc_groups(tree)
    if not wc:
        return []
    parts = []
    for c, g in wc.items():
        a = g["attrs"]
        m = str(a.get("metric", ""))
        mc = f", largest Monte Carlo sample {qty(a['mc_max'], _unit(m))}" if "mc_max" in a else ""
        parts.append(
            f"{esc(label_of(c))} {esc(m)} {qty(a.get('value'), _unit(m))} "
            f"(at {esc(a.get('faces', 'interior'))}{mc})"
        )
    return [Finding("worst", "Worst case in the uncertainty box: " + "; ".join(parts) + ".")]


register(
    View(
        "worst_case",
        "Worst case",
        figures=_worst_case_figures,
        section=_worst_case_section,
        findings=_worst_case_findings,
        holds="the worst-case search (/worst_case)",
        order=20,
    )
)


# ----------------------------------------------------------------------------------------
# /margin


def _margin_groups(tree) -> dict[str, dict[str, dict]]:
    out = {c: {k: v for k, v in groups(g).items() if "attrs" in v} for c, g in groups(tree).items()}
    return {c: g for c, g in out.items() if g}


def _alpha_cells(a: Mapping[str, Any], metric: str, shared: str | None) -> list[str]:
    """[meets at α, breaks at α, the metric there] of one margin's attributes; the metric
    with its unit unless the table's header has it (``shared``)."""
    if bool(a.get("meets_at_study_box")) or "alpha_hi" not in a:
        return ["≥ 1 (meets at the study box)", "–", "–"]
    there = _metric_value(metric, a.get("value_hi"))
    if shared is None:
        there = qty(a.get("value_hi"), _unit(metric))
    return [num(a.get("alpha_lo")), num(a["alpha_hi"]), there]


def _margin_section(tree, results, figs) -> str:
    mg = _margin_groups(tree)
    if not mg:
        return ""
    units = {
        display_unit(_unit(str(m["attrs"].get("metric", k))))[0]
        for g in mg.values()
        for k, m in g.items()
    }
    shared = units.pop() if len(units) == 1 else None  # else each cell carries its unit
    rows, per = [], []
    for c, g in mg.items():
        for k, m in g.items():
            a = m["attrs"]
            metric = str(a.get("metric", k))
            limit = qty(a.get("limit"), _unit(metric))
            rows.append([swatch(c), f"{esc(k)} ≤ {limit}", *_alpha_cells(a, metric, shared)])
            for p, q in groups(m.get("per_parameter")).items():
                per.append(
                    [
                        swatch(c),
                        f"{esc(k)} ≤ {limit}",
                        esc(p),
                        *_alpha_cells(q.get("attrs", {}), metric, shared),
                    ]
                )
    there = "worst value at the breaking α" + (f" [{esc(shared)}]" if shared else "")
    head = ["controller", "requirement", "meets at α", "breaks at α", there]
    per_html = (
        ""
        if not per
        else '<p class="note">Only one parameter uncertain at a time.</p>\n'
        + table(head[:2] + ["parameter"] + head[2:], per, names=3, id="margin_per_parameter")
    )
    return section(
        "Robustness margins",
        '<p class="note">The largest scaling α of the uncertainty box about the nominal plant '
        "(α = 1: the study's box) at which the worst case still meets the requirement: it "
        "meets it at the first α and breaks it at the second, where the worst plant's metric "
        "is the last column (in the requirement's unit).</p>",
        table(head, rows, names=2, id="margin"),
        per_html,
        figs=figs,
    )


def _margin_findings(tree, results) -> list[Finding]:
    from ductjax.figures.plots import label_of

    mg = _margin_groups(tree)
    if not mg:
        return []
    parts = []
    for c, g in mg.items():
        meets = {
            k: bool(m["attrs"].get("meets_at_study_box")) or "alpha_hi" not in m["attrs"]
            for k, m in g.items()
        }
        if all(meets.values()):
            parts.append(f"{esc(label_of(c))} meets every requirement at the study's box (α ≥ 1)")
            continue
        k = min((k for k in g if not meets[k]), key=lambda k: float(g[k]["attrs"]["alpha_lo"]))
        a = g[k]["attrs"]
        parts.append(
            f"{esc(label_of(c))} α = {num(a['alpha_lo'], 2)} (binding: {esc(k)} ≤ "
            f"{qty(a.get('limit'), _unit(str(a.get('metric', k))))})"
        )
    return [
        Finding(
            "margin",
            "Margin, the share α of the uncertainty box in which the worst case still meets "
            "the requirements (1 = the study's box): " + "; ".join(parts) + ".",
        )
    ]


register(
    View(
        "margin",
        "Robustness margins",
        section=_margin_section,
        findings=_margin_findings,
        holds="the robustness margins (/margin)",
        order=25,
    )
)
