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
    limit_text,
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
    reqs = ", ".join(limit_text(r, x) for r, x in zip(names, lims))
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


def _metric_groups(tree) -> dict[str, dict]:
    """The controllers' metric searches (``/worst_case/<c>`` with its ``metric`` attribute);
    a study of formula requirements alone has none (docs/results-format.md)."""
    return {c: g for c, g in groups(tree).items() if "metric" in g.get("attrs", {})}


def _formula_searches(tree) -> dict[str, dict[str, dict]]:
    """requirement name -> controller -> its formula search's group
    (``/worst_case/<c>/requirements/<name>``, docs/results-format.md), in stored order."""
    out: dict[str, dict[str, dict]] = {}
    for c, g in groups(tree).items():
        for r, q in groups(g.get("requirements")).items():
            if "attrs" in q:
                out.setdefault(r, {})[c] = q
    return out


def _rho_unit(results, r: str) -> str:
    """The unit of requirement r's ρ where the study's formula gives one, else ""."""
    from ductjax.figures.views.runs import _formula_unit, _monitors

    m = _monitors(results).get(r)
    return _formula_unit(m) if m is not None else ""


def _boolean_only(results, r: str) -> bool:
    """Whether requirement r's formula reads boolean signals alone (its ρ is then ±∞)."""
    from ductjax.figures.views.runs import _monitors

    m = _monitors(results).get(r)
    return m is not None and all(m.kinds[s] != "real" for s in m.signals)


def _worst_case_figures(tree, results) -> list[FigureSpec]:
    """The worst-case trajectories (``/worst_case/<c>/signals`` and, for each formula
    requirement, ``/worst_case/<c>/requirements/<name>/signals``, docs/model.md §13)
    against the nominal run; none for a search whose groups store no signals."""
    from ductjax.figures import plots

    out = []
    for r, by_c in _formula_searches(tree).items():
        runs = {c: q["signals"] for c, q in by_c.items() if isinstance(q.get("signals"), Mapping)}
        if not runs:
            continue
        formula = str(next(iter(by_c.values()))["attrs"].get("formula", ""))
        nom = {c: results.nominal[c]["signals"] for c in runs if c in results.nominal}
        out.append(
            FigureSpec(
                f"worst_case_trajectories_{r}",
                f"Each controller at the worst plant of its search on {r} (ρ ≥ 0 of "
                f"{formula}; dashed) against its nominal run (solid): position error "
                "e_pos(t) and the path in the plane. The worst plant's run uses the first of "
                "the search's shared disturbance draws.",
                lambda nom=nom, runs=runs: plots.plot_worst_case_runs(nom, runs),
                wide=True,
            )
        )
    worst = {
        c: g["signals"] for c, g in groups(tree).items() if isinstance(g.get("signals"), Mapping)
    }
    if not worst:
        return out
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
        ),
        *out,
    ]


def _worst_case_section(tree, results, figs) -> str:
    """One column per controller (the table stays narrow however many parameters are
    uncertain): the metric at the worst plant, the largest Monte Carlo sample, the cost,
    the faces of the box and the worst plant, then the cross-evaluation."""
    formulas = _formula_html(tree, results)
    wc = _metric_groups(tree)
    if not wc:
        return section("Worst case", *formulas, figs=figs) if formulas else ""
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
        *formulas,
        figs=figs,
    )


def _formula_html(tree, results) -> list[str]:
    """The note and one table per formula requirement's worst-case search: one column per
    controller, the formula, the worst ρ, the lowest Monte Carlo ρ, the cost, the faces, the
    worst plant and every controller's ρ at that plant ([] when there is no such search)."""
    from ductjax.figures.plots import label_of

    searches = _formula_searches(tree)
    if not searches:
        return []
    out = [
        '<p class="note">The worst plant of each controller for each formula requirement (ρ ≥ 0 '
        "meets it): the lowest robustness ρ found by the search (the minimum over the shared "
        "disturbance draws; −∞ is a run that diverged or broke the formula with no finite "
        "margin), the lowest among the Monte Carlo samples, the cost in forward-run "
        "equivalents, the box faces, the worst plant's parameters, and each controller's ρ "
        "there.</p>"
    ]
    for r, by_c in searches.items():
        ctrls = list(by_c)
        unit = _rho_unit(results, r)

        def attr(c: str, k: str, by_c=by_c) -> Any:
            return by_c[c]["attrs"].get(k, "")

        def sub(c: str, g: str, k: str, by_c=by_c) -> Any:
            return by_c[c].get(g, {}).get("attrs", {}).get(k, "")

        params = list(
            dict.fromkeys(p for q in by_c.values() for p in q.get("params", {}).get("attrs", {}))
        )
        rows = [
            ["formula", *(esc(attr(c, "formula")) for c in ctrls)],
            [headed("worst ρ", unit), *(shown(attr(c, "value"), unit) for c in ctrls)],
            [
                headed("lowest Monte Carlo ρ", unit),
                *(shown(attr(c, "mc_min"), unit) for c in ctrls),
            ],
            ["cost [forward runs]", *(count(attr(c, "n_simulations")) for c in ctrls)],
            ["on the box faces", *(esc(attr(c, "faces")) for c in ctrls)],
            *(
                [_param_head(p), *(_param_value(p, sub(c, "params", p)) for c in ctrls)]
                for p in params
            ),
            *(
                [
                    headed(f"ρ of {label_of(w)} at this plant", unit),
                    *(shown(sub(c, "cross", w), unit) for c in ctrls),
                ]
                for w in ctrls
            ),
        ]
        out.append(f"<h3>{esc(r)} (ρ ≥ 0)</h3>")
        out.append(table(["", *(swatch(c) for c in ctrls)], rows, id=f"worst_case_{r}", keys=(1,)))
    return out


def _worst_case_findings(tree, results) -> list[Finding]:
    from ductjax.figures.plots import label_of

    wc = _metric_groups(tree)
    formulas = [_formula_finding(r, by_c, results) for r, by_c in _formula_searches(tree).items()]
    # one line for the topic (the verdict keeps a topic's first line only)
    out = (
        "Worst case in the uncertainty box of each formula requirement (ρ ≥ 0 meets it): "
        + "; ".join(formulas)
        + "."
        if formulas
        else ""
    )
    if not wc:
        return [Finding("worst", out)] if out else []
    parts = []
    for c, g in wc.items():
        a = g["attrs"]
        m = str(a.get("metric", ""))
        mc = f", largest Monte Carlo sample {qty(a['mc_max'], _unit(m))}" if "mc_max" in a else ""
        parts.append(
            f"{esc(label_of(c))} {esc(m)} {qty(a.get('value'), _unit(m))} "
            f"(at {esc(a.get('faces', 'interior'))}{mc})"
        )
    said = "Worst case in the uncertainty box: " + "; ".join(parts) + "."
    return [Finding("worst", f"{said} {out}" if out else said)]


def _rho_words(v: Any, unit: str, boolean: bool) -> str:
    """ "rho = −0.72 m", or "rho = −∞ (a diverged run)" for −∞."""
    try:
        diverged = float(v) == -np.inf
    except (TypeError, ValueError):
        diverged = False
    if not diverged:
        return f"ρ = {qty(v, unit)}"
    # A formula on boolean signals alone has ρ = ±∞ whatever the run; one on real signals
    # reaches −∞ only where the run failed (docs/model.md §13).
    return "ρ = −∞ (" + ("a broken boolean condition" if boolean else "a diverged run") + ")"


def _formula_finding(r: str, by_c: Mapping[str, dict], results) -> str:
    """One formula requirement's worst case in words: "stay_in_duct ρ = −∞ (a diverged
    run) for both controllers"."""
    from ductjax.figures.plots import label_of

    unit, boolean = _rho_unit(results, r), _boolean_only(results, r)
    words = {c: _rho_words(q["attrs"].get("value"), unit, boolean) for c, q in by_c.items()}
    if len(set(words.values())) == 1 and len(words) > 1:
        said = (
            f"{next(iter(words.values()))} for {'both' if len(words) == 2 else 'all'} controllers"
        )
    else:
        said = ", ".join(f"{esc(label_of(c))} {w}" for c, w in words.items())
    return f"{esc(r)} {said}"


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


def _alpha_cells(a: Mapping[str, Any], unit: str, shared: str | None) -> list[str]:
    """[meets at α, breaks at α, the value there] of one margin's attributes, the value
    stored in ``unit``; with its unit unless the table's header has it (``shared``)."""
    if bool(a.get("meets_at_study_box")) or "alpha_hi" not in a:
        return ["≥ 1 (meets at the study box)", "–", "–"]
    there = shown(a.get("value_hi"), unit)
    if shared is None:
        there = qty(a.get("value_hi"), unit)
    return [num(a.get("alpha_lo")), num(a["alpha_hi"]), there]


def _margin_label(k: str, a: Mapping[str, Any]) -> str:
    """A margin's requirement: "pos_rms ≤ 50 mm" for a metric limit, the name, formula and
    "ρ ≥ 0" for a formula (its margin is against ρ ≥ 0, docs/results-format.md)."""
    if "formula" in a:
        return f"{esc(k)}: {esc(a['formula'])}, ρ ≥ 0"
    return limit_text(k, a.get("limit"), str(a.get("metric", k)))


def _margin_section(tree, results, figs) -> str:
    mg = _margin_groups(tree)
    if not mg:
        return ""

    def unit_of(k: str, a: Mapping[str, Any]) -> str:
        return _rho_unit(results, k) if "formula" in a else _unit(str(a.get("metric", k)))

    units = {display_unit(unit_of(k, m["attrs"]))[0] for g in mg.values() for k, m in g.items()}
    shared = units.pop() if len(units) == 1 else None  # else each cell carries its unit
    rows, per = [], []
    for c, g in mg.items():
        for k, m in g.items():
            a = m["attrs"]
            metric = unit_of(k, a)
            limit = _margin_label(k, a)
            rows.append([swatch(c), limit, *_alpha_cells(a, metric, shared)])
            for p, q in groups(m.get("per_parameter")).items():
                per.append(
                    [
                        swatch(c),
                        limit,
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
            f"{esc(label_of(c))} α = {num(a['alpha_lo'], 2)} (binding: {_margin_label(k, a)})"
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
