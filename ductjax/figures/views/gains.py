"""The views of the gain and parameter analyses: the robust gain tuning (``/tuning``), the gain
sensitivity with the per-sample parameter gradients (``/sensitivity``) and the Sobol indices
(``/gsa``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ductjax.figures.views import FigureSpec, Finding, View, register
from ductjax.figures.views._format import (
    count,
    display_unit,
    esc,
    groups,
    num,
    pct,
    qty,
    section,
    swatch,
    table,
)
from ductjax.figures.views._format import metric_unit as _unit

__all__ = ["spread_scaled_index"]


def _metric_of(tree: Mapping[str, Any] | None, default: str = "pos_rms") -> str:
    return next(
        (
            str(g["attrs"]["metric"])
            for g in groups(tree).values()
            if "metric" in g.get("attrs", {})
        ),
        str((tree or {}).get("attrs", {}).get("metric", default)),
    )


#: (attribute, label, how to show it) of a settings table
Setting = tuple[str, str, Callable[[Any], str]]


def _settings(title: str, attrs: Mapping[str, Any], spec: Sequence[Setting]) -> str:
    """The attributes named in ``spec`` that ``attrs`` has, as a folded two-column table
    (label, value): the settings behind a section, readable, not a dump."""
    rows = [[esc(label), show(attrs[k])] for k, label, show in spec if k in attrs]
    if not rows:
        return ""
    return (
        f"<details><summary>{title}</summary>\n"
        + table(["setting", "value"], rows)
        + "\n</details>"
    )


def _text(v: Any) -> str:
    return esc(v)


def _seconds(v: Any) -> str:
    return f"{num(v)} s"


# ----------------------------------------------------------------------------------------
# /tuning


def _history(g: Mapping[str, Any]) -> np.ndarray | None:
    """The per-step objective of a /tuning/<controller> group, under whichever name it has."""
    for k in ("history", "history_J", "objective", "loss"):
        if k in g and np.ndim(g[k]) == 1:
            return np.asarray(g[k], float)
    for k, v in g.items():
        if k.startswith("history") and not isinstance(v, Mapping) and np.ndim(v) == 1:
            return np.asarray(v, float)
    return None


def _tuning_figures(tree, results) -> list[FigureSpec]:
    from ductjax.figures import plots

    metric = _metric_of(tree, results.config.tuning.metric)
    u, k = display_unit(_unit(metric))
    hist = {c: k * h for c, g in groups(tree).items() if (h := _history(g)) is not None and len(h)}
    if not hist:
        return []
    return [
        FigureSpec(
            "tuning_history",
            "The robust tuning objective (mean + λ·CVaR of the metric on the training samples) "
            "at each optimiser step.",
            lambda: plots.plot_tuning_history(hist, metric, u),
        )
    ]


_TUNING_SETTINGS: tuple[Setting, ...] = (
    ("optimizer", "optimiser", _text),
    ("steps", "steps", count),
    ("tuned_step", "step whose gains are kept", count),
    ("learning_rate", "learning rate", num),
    ("cvar_alpha", "CVaR level α", num),
    ("cvar_weight", "CVaR weight λ", num),
    ("effort_weight", "effort weight", num),
    ("heldout_n_ok_initial", "held-out samples ok, paper gains", count),
    ("heldout_n_ok_tuned", "held-out samples ok, tuned gains", count),
    ("seconds", "run time", _seconds),
)


def _tuning_section(tree, results, figs) -> str:
    """Per tuned controller one comparison table, paper (study) gains against tuned gains
    with the held-out metric [95% CI] of each, the paired improvement [95% CI] and the win
    rate (docs/results-format.md, ``/tuning``), then its settings, folded."""
    parts = []
    for c, g in groups(tree).items():
        if "gain_names" not in g:
            continue
        a = g.get("attrs", {})
        names = [str(n) for n in g["gain_names"]]
        metric = str(a.get("metric", "pos_rms"))
        unit = display_unit(_unit(metric))[0]
        gain = {
            k: np.asarray(g[k])
            for k in ("initial", "tuned")
            if k in g and np.size(g[k]) == len(names)
        }

        k_unit = display_unit(_unit(metric))[1]

        def ci(key: str, a=a, k=k_unit) -> str:
            lo, hi = a[key + "_ci95_lo"], a[key + "_ci95_hi"]
            return f"{num(k * a[key])} [{num(k * lo)}, {num(k * hi)}]"

        held = {"initial": "heldout_J_initial", "tuned": "heldout_J_tuned"}
        has_held = all(k + s in a for k in held.values() for s in ("", "_ci95_lo", "_ci95_hi"))
        head = ["gains", *map(esc, names)]
        if has_held:
            head.append(f"held-out mean {esc(metric)} [{esc(unit)}] [95% CI]")
        rows = []
        for k, label in (("initial", "paper gains (the study's)"), ("tuned", "tuned gains")):
            if k in gain:
                rows.append(
                    [label, *(num(v, 4) for v in gain[k])] + ([ci(held[k])] if has_held else [])
                )
        imp = "heldout_improvement"
        body = table(head, rows)
        if all(imp + s in a for s in ("", "_ci95_lo", "_ci95_hi")) and "heldout_win_rate" in a:
            n_held = int(a.get("heldout_stop", 0)) - int(a.get("heldout_start", 0))
            body = body.removesuffix("\n</table>") + (
                f'\n<tr class="key"><td class="name">improvement (paired, initial − tuned)</td>'
                f'<td class="name" colspan="{len(names)}">tuned better on '
                f"{pct(a['heldout_win_rate'])} of the {n_held} held-out samples</td>"
                + (f"<td>{ci(imp)}</td>" if has_held else "")
                + "</tr>\n</table>"
            )
        note = ""
        if "heldout_start" in a and "train_stop" in a:
            note = (
                f'<p class="note">Trained on samples {int(a.get("train_start", 0))}..'
                f"{int(a['train_stop']) - 1}; held out (disjoint): {int(a['heldout_start'])}.."
                f"{int(a.get('heldout_stop', 0)) - 1}, the same samples for both gain sets.</p>"
            )
        parts.append(
            f"<h3>{swatch(c)}</h3>\n{body}\n{note}"
            + _settings("Tuning settings", a, _TUNING_SETTINGS)
        )
    if not parts:
        return ""
    return section("Robust gain tuning", *parts, figs=figs)


register(
    View(
        "tuning",
        "Robust gain tuning",
        figures=_tuning_figures,
        section=_tuning_section,
        holds="the robust gain tuning (/tuning)",
        order=60,
    )
)


# ----------------------------------------------------------------------------------------
# /sensitivity


def spread_scaled_index(g: Mapping[str, Any], results) -> dict[str, dict[str, float]]:
    """parameter -> {index, mean_abs, sd} of one /sensitivity/<controller> group: the mean
    over samples of |∂m/∂p| times the parameter's spread sd(p) over the same samples, over
    J (the relative change of the mean metric per standard deviation of p; the ranking
    ``ductjax sensitivity`` prints). sd(p) is that of the file's /samples, or of the study's
    draws when the file has none."""
    grads = g.get("param_grad")
    J = float(g.get("attrs", {}).get("J", np.nan))
    if not isinstance(grads, Mapping) or not np.isfinite(J) or J == 0:
        return {}
    grads = {p: np.asarray(v, float) for p, v in grads.items() if p != "attrs" and np.size(v)}
    if not grads:
        return {}
    n = max(len(v) for v in grads.values())
    samples = results.samples
    if not all(p in samples and len(samples[p]) >= len(v) for p, v in grads.items()):
        from ductjax.engine.montecarlo import draw_samples

        samples = draw_samples(results.config, np.arange(n))
    out = {}
    for p, v in grads.items():
        mean_abs = float(np.nanmean(np.abs(v)))
        sd = float(np.std(np.asarray(samples[p], float)[: len(v)]))
        out[p] = {"index": mean_abs * sd / J, "mean_abs": mean_abs, "sd": sd}
    return out


def _indices(tree, results) -> dict[str, dict[str, dict[str, float]]]:
    return {c: idx for c, g in groups(tree).items() if (idx := spread_scaled_index(g, results))}


def _sensitivity_figures(tree, results) -> list[FigureSpec]:
    from ductjax.figures import plots

    out: list[FigureSpec] = []
    metric = _metric_of(tree)
    for c, g in groups(tree).items():
        if "gain_names" in g and "elasticity" in g:
            names, e = list(g["gain_names"]), np.asarray(g["elasticity"], float)
            out.append(
                FigureSpec(
                    f"sensitivity_elasticity_{c}",
                    f"Gain elasticities g·∂J/∂g / J of {plots.label_of(c)} (J = mean {metric} over "
                    "the samples): a bar of 0.1 means a 1% larger gain changes J by 0.1%.",
                    lambda names=names, e=e, c=c, metric=metric: plots.plot_elasticity_tornado(
                        names, e, c, metric=metric
                    ),
                )
            )
    idx = _indices(tree, results)
    if idx:
        index = {c: {p: v["index"] for p, v in ps.items()} for c, ps in idx.items()}
        out.append(
            FigureSpec(
                # the name it had when it showed the raw gradients
                "sensitivity_param_grad",
                f"Which uncertain parameter drives {metric}: the spread-scaled index mean "
                f"|∂{metric}/∂p| × sd(p) / J, the relative change of the mean {metric} per "
                "standard deviation of the parameter (dimensionless, so the parameters compare).",
                lambda: plots.plot_param_importance(index, metric),
            )
        )
    return out


_SENSITIVITY_SETTINGS: tuple[Setting, ...] = (
    ("n_ok", "samples that finished ok", count),
    ("n_samples", "samples", count),
    ("mode", "differentiation", _text),
    ("fd_samples", "finite-difference check: samples", count),
    ("fd_step", "finite-difference check: relative step", num),
    ("fd_max_rel_err", "finite-difference check: largest relative error", num),
    ("seconds", "run time", _seconds),
)


def _sensitivity_section(tree, results, figs) -> str:
    """Lead (the most influential gain of each controller, by |elasticity|, and the parameter
    that drives the metric), the figures, then per controller the gains' and the parameters'
    tables and the settings, folded."""
    from ductjax.figures.plots import label_of
    from ductjax.model.params import units

    lines, details = [], []
    metric = _metric_of(tree)
    idx = _indices(tree, results)
    for c, g in groups(tree).items():
        a = g.get("attrs", {})
        parts = []
        if "gain_names" in g and "elasticity" in g:
            names, e = [str(n) for n in g["gain_names"]], np.asarray(g["elasticity"], float)
            if np.isfinite(e).any():
                i = int(np.nanargmax(np.abs(e)))
                lines.append(
                    f"{names[i]} for {label_of(c)} (elasticity {e[i]:+.3g}: 1 % more "
                    f"{names[i]} changes J by {e[i]:+.3g} %)"
                )
            cols = [
                (k, h)
                for k, h in (
                    ("elasticity", "elasticity"),
                    ("grad", "∂J/∂g"),
                    ("fd_rel_err", "FD rel. error"),
                )
                if k in g and np.size(g[k]) == len(names)
            ]
            rows = [
                [esc(names[j]), *(num(np.asarray(g[k])[j]) for k, _ in cols)]
                for j in np.argsort(-np.abs(e), kind="stable")
            ]
            parts.append(table(["gain", *(h for _, h in cols)], rows))
        if c in idx:
            mu, pu = display_unit(_unit(metric)), units()
            rows = []
            for p, v in sorted(idx[c].items(), key=lambda x: -x[1]["index"]):
                su, sk = display_unit(pu.get(p, ""))
                rows.append(
                    [
                        esc(p),
                        num(v["index"]),
                        f"{num(v['mean_abs'] * mu[1] / sk)} {esc(mu[0])}"
                        + (f"/{esc(su)}" if su else ""),
                        f"{num(v['sd'] * sk)} {esc(su)}".rstrip(),
                    ]
                )
            parts.append(
                table(
                    ["parameter", "index = mean |∂m/∂p| · sd(p) / J", "mean |∂m/∂p|", "sd(p)"], rows
                )
            )
        if parts:
            J = f"; J = mean {esc(metric)} = {qty(a['J'], _unit(metric))}" if "J" in a else ""
            details.append(
                f"<details><summary>{swatch(c)}: gains, parameters{J}</summary>\n"
                + "\n".join(parts)
                + _settings("settings", a, _SENSITIVITY_SETTINGS)
                + "</details>"
            )
    if not details:
        return ""
    lead = ""
    if lines:
        lead = (
            f"The most influential gain on the mean {esc(metric)} (J): "
            + esc("; ".join(lines))
            + "."
        )
    driver = _driver_text(idx, metric)
    if driver:
        lead += (" " if lead else "") + f"The parameter that drives {esc(metric)}: {driver}."
    return section("Gain sensitivity", figs=figs, lead=lead, after=details)


def _driver_text(idx: Mapping[str, Mapping[str, Mapping[str, float]]], metric: str) -> str:
    """ "mu_y drives pos_rms: ..." from the spread-scaled indices of every controller."""
    from ductjax.figures.plots import label_of

    if not idx:
        return ""
    top = {c: max(ps, key=lambda p: ps[p]["index"]) for c, ps in idx.items()}
    score = {p: max(ps[p]["index"] for ps in idx.values() if p in ps) for p in set(top.values())}
    p = max(score, key=score.get)
    vals = " and ".join(
        f"{num(ps[p]['index'], 3)} ({esc(label_of(c))})" for c, ps in idx.items() if p in ps
    )
    rest = sorted(
        {q for ps in idx.values() for q in ps if q != p},
        key=lambda q: -max(ps.get(q, {"index": 0})["index"] for ps in idx.values()),
    )
    nxt = ""
    if rest:
        q = rest[0]
        nxt = f"; the next, {esc(q)}, " + " / ".join(
            num(ps[q]["index"], 2) for ps in idx.values() if q in ps
        )
    return (
        f"<b>{esc(p)}</b> (spread-scaled index mean |∂{esc(metric)}/∂p| × sd(p) / J, the "
        f"relative change of the mean {esc(metric)} per standard deviation of p: {vals}{nxt})"
    )


def _sensitivity_findings(tree, results) -> list[Finding]:
    text = _driver_text(_indices(tree, results), _metric_of(tree))
    return [Finding("driver", f"The parameter that drives it: {text}.")] if text else []


register(
    View(
        "sensitivity",
        "Gain sensitivity",
        figures=_sensitivity_figures,
        section=_sensitivity_section,
        findings=_sensitivity_findings,
        holds="the gain sensitivities (/sensitivity)",
        order=65,
    )
)


# ----------------------------------------------------------------------------------------
# /gsa


def _sobol(tree) -> dict[str, dict[str, Any]]:
    idx = {}
    for c, g in groups(tree).items():
        if all(k in g for k in ("names", "S1", "ST")):
            n = len(g["names"])
            idx[c] = {
                k: np.asarray(g.get(k, np.zeros(n)), float)
                for k in ("S1", "S1_conf", "ST", "ST_conf")
            } | {"names": [str(x) for x in g["names"]]}
    return idx


def _gsa_figures(tree, results) -> list[FigureSpec]:
    from ductjax.figures import plots

    idx = _sobol(tree)
    if not idx:
        return []
    metric = _metric_of(tree)
    return [
        FigureSpec(
            "gsa_sobol",
            f"Sobol first-order (S1) and total (ST) indices of {metric} for each uncertain "
            "parameter, with their confidence intervals: the share of the variance each explains.",
            lambda: plots.plot_sobol_indices(idx, metric),
            wide=True,
        )
    ]


_GSA_SETTINGS: tuple[Setting, ...] = (
    ("n_base", "base samples N", count),
    ("n_evaluations", "runs", count),
    ("n_not_ok", "runs that did not finish ok", count),
    ("conf_level", "confidence level", num),
    ("fixed", "parameters held fixed", lambda v: esc(v) or "none"),
)


def _gsa_section(tree, results, figs) -> str:
    """Lead (the most influential parameter of each controller, by the total Sobol index
    ST), the figure, then the indices and the settings, folded."""
    from ductjax.figures.plots import label_of

    lines, details = [], []
    metric = _metric_of(tree)
    for c, g in _sobol(tree).items():
        st = g["ST"]
        if not len(st) or not np.isfinite(st).any():
            continue
        names = g["names"]
        i = int(np.nanargmax(st))
        lines.append(
            f"{names[i]} for {label_of(c)} (ST {st[i]:.2g}: it explains "
            f"{100 * min(st[i], 1.0):.0f} % of the variance, with its interactions)"
        )
        rows = [
            [
                esc(names[j]),
                f"{num(g['S1'][j], 2)} ± {num(g['S1_conf'][j], 2)}",
                f"{num(st[j], 2)} ± {num(g['ST_conf'][j], 2)}",
            ]
            for j in np.argsort(-st, kind="stable")
        ]
        details.append(
            f"<details><summary>{swatch(c)}: Sobol indices</summary>\n"
            + table(["parameter", "S1 ± conf.", "ST ± conf."], rows)
            + _settings("settings", tree[c].get("attrs", {}), _GSA_SETTINGS)
            + "</details>"
        )
    if not lines:
        return ""
    lead = f"The most influential parameter on {esc(metric)}: " + esc("; ".join(lines)) + "."
    return section("Global sensitivity", figs=figs, lead=lead, after=details)


def _gsa_findings(tree, results) -> list[Finding]:
    from ductjax.figures.plots import label_of

    idx = _sobol(tree)
    tops = {c: int(np.nanargmax(g["ST"])) for c, g in idx.items() if np.isfinite(g["ST"]).any()}
    if not tops:
        return []
    parts = [
        f"{esc(idx[c]['names'][i])} for {esc(label_of(c))} (Sobol total index ST {num(idx[c]['ST'][i], 2)})"
        for c, i in tops.items()
    ]
    return [Finding("driver", "The parameter that drives it: " + "; ".join(parts) + ".")]


register(
    View(
        "gsa",
        "Global sensitivity",
        figures=_gsa_figures,
        section=_gsa_section,
        findings=_gsa_findings,
        holds="the Sobol indices (/gsa)",
        order=70,
    )
)
