"""The views of the groups every ``ductjax run`` writes: the requirement verdicts
(``/requirements``), the Monte Carlo summary (``/summary`` with ``/metrics`` and ``/errors``),
the paired comparisons (``/summary/paired``) and the nominal run (``/nominal``)."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ductjax.figures.views import FigureSpec, Finding, View, register
from ductjax.figures.views._format import (
    count,
    display_unit,
    esc,
    headed,
    limit_text,
    meaningful,
    num,
    pct,
    qty,
    section,
    shown,
    swatch,
    table,
)
from ductjax.figures.views._format import metric_unit as _unit

__all__ = [
    "DISTRIBUTION_METRICS",
    "headline",
    "stored_limits",
    "stored_requirements",
    "requirement_state",
]

#: the metrics whose distributions and paired differences are drawn
DISTRIBUTION_METRICS = ("pos_rms", "pos_ss", "pos_max")
#: the metric the verdict ranks the controllers by
RANK_METRIC = "pos_rms"


def _head(m: str) -> str:
    """A metric with its display unit, for a table header or a row name."""
    return headed(m, _unit(m))


def _shown(m: str, v: Any) -> str:
    """A stored value of metric ``m`` in its display unit, 3 significant digits."""
    return shown(v, _unit(m))


def _metrics_shown(results, present) -> list[str]:
    """The summary metrics present in the file that mean something in this study."""
    from ductjax.analysis.study import SUMMARY_METRICS

    order = [m for m in SUMMARY_METRICS if m in present]
    return [m for m in order + sorted(set(present) - set(order)) if meaningful(m, results.config)]


def _ok(results, controller: str) -> np.ndarray:
    from ductjax.model.metrics import STATUS_OK

    return np.asarray(results.metrics[controller]["status"]) == STATUS_OK


# ----------------------------------------------------------------------------------------
# /requirements


def stored_limits(req: Mapping[str, Any]) -> tuple[list[str], tuple[tuple[str, float], ...]]:
    """(controllers, ((metric, limit), ...)) of a /requirements tree."""
    from ductjax.engine.verdicts import ALL

    attrs = (req or {}).get("attrs", {})
    ctrls = [str(c) for c in attrs.get("controllers", [])]
    names = [str(r) for r in attrs.get("requirements", []) if str(r) != ALL]
    if ctrls:  # the scalar limits only: a formula (docs/model.md §16) has no metric to sweep
        names = [r for r in names if "formula" not in req[ctrls[0]][r]["attrs"]]
    if not ctrls or not names:
        return [], ()
    return ctrls, tuple((r, float(req[ctrls[0]][r]["attrs"]["limit"])) for r in names)


def stored_requirements(req: Mapping[str, Any]) -> tuple[list[str], list[tuple[str, str]]]:
    """(controllers, ((name, label), ...)) of every requirement of a /requirements tree, in
    the study's order: a metric's limit labelled "metric ≤ limit", a formula (docs/model.md
    §16) by its name and formula."""
    from ductjax.engine.verdicts import ALL

    attrs = (req or {}).get("attrs", {})
    ctrls = [str(c) for c in attrs.get("controllers", [])]
    names = [str(r) for r in attrs.get("requirements", []) if str(r) != ALL]
    if not ctrls or not names:
        return [], []
    out = []
    for r in names:
        a = req[ctrls[0]][r]["attrs"]
        if "formula" in a:
            out.append((r, f"{esc(r)}: <code>{esc(str(a['formula']))}</code>"))
        else:
            out.append((r, limit_text(r, float(a["limit"]))))
    return ctrls, out


def requirement_state(a: Mapping[str, Any], target: float) -> str:
    """ "certified" (the one-sided upper bound is below the target p_fail), "failed" (the
    interval's lower end is above it: the rate is over the target) or "undecided"."""
    if bool(a["certified"]):
        return "certified"
    return "failed" if float(a["p_fail_lo"]) > target else "undecided"


def _requirements_figures(req, results) -> list[FigureSpec]:
    return _p_fail_figures(req, results) + _rho_figures(req, results)


def _p_fail_figures(req, results) -> list[FigureSpec]:
    from ductjax.engine.verdicts import exceedance_curves
    from ductjax.figures import plots

    ctrls, limits = stored_limits(req)
    ctrls = [c for c in ctrls if c in results.metrics]
    if not ctrls or not limits:
        return []
    conf = float(req["attrs"]["confidence"])
    eps = float(req["attrs"]["target_p_fail"])
    curves = exceedance_curves({c: results.metrics[c] for c in ctrls}, limits, conf)
    from ductjax.model.metrics import METRIC_UNITS

    return [
        FigureSpec(
            "requirements_p_fail",
            "p_fail against the limit: for every limit x, the share of Monte Carlo samples whose "
            f"metric exceeds x, with its exact {100 * conf:g}% Clopper–Pearson band; the dashed "
            "line is the study's limit (the verdict table reads the curves there), the dotted one "
            "the target p_fail.",
            lambda: plots.plot_p_fail_vs_limit(curves, METRIC_UNITS, conf, target_p_fail=eps),
            wide=True,
        )
    ]


def _monitors(results) -> dict[str, Any]:
    """The study's compiled formulas by requirement name ({} where the config has none)."""
    try:
        return {m.name: m for m in results.config.monitors()}
    except Exception:  # noqa: BLE001 - a stored config this code cannot compile: no levels
        return {}


def _formula_unit(monitor: Any) -> str:
    """The unit of a formula's ρ: its real signals' one unit, or "" when they differ."""
    from ductjax.model.signals import units

    found = {units()[s] for s in monitor.signals if monitor.kinds[s] == "real"}
    return found.pop() if len(found) == 1 else ""


def _wrapped(text: str, width: int = 58) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def _rho_of(req, results, c: str, r: str) -> np.ndarray:
    """ρ of every sample of controller c on requirement r, as the verdict reads it: the
    stored ρ of a formula, limit − metric of a limit; −inf where the sample fails whatever
    its value (status not ok, a NaN ρ or a non-finite metric)."""
    a = req[c][r]["attrs"]
    if "formula" in a:
        v = np.asarray(req[c][r]["rho"], np.float64)
    else:
        v = float(a["limit"]) - np.asarray(results.metrics[c][r], np.float64)
        v = np.where(np.isinf(v), np.nan, v)
    return np.where(_ok(results, c) & ~np.isnan(v), v, -np.inf)


def _rho_figures(req, results) -> list[FigureSpec]:
    """For a study with a formula requirement: the ρ distributions of every requirement
    (its limits' too), and the worst samples' trajectories of the formulas whose ``worst``
    the file holds (docs/results-format.md)."""
    from ductjax.figures import plots
    from ductjax.model.metrics import METRIC_UNITS

    ctrls, labels = stored_requirements(req)
    ctrls = [c for c in ctrls if c in results.metrics]
    # Limits alone have their p_fail-against-limit figure, which says the same.
    if not ctrls or not any("formula" in req[ctrls[0]][r]["attrs"] for r, _ in labels):
        return []
    monitors = _monitors(results)
    rho, counts, titles, units = {}, {}, {}, {}
    for r, _ in labels:
        a = req[ctrls[0]][r]["attrs"]
        rho[r] = {c: _rho_of(req, results, c, r) for c in ctrls}
        counts[r] = {
            c: (
                int(req[c][r]["attrs"]["n_fail"]),
                int(np.count_nonzero(~_ok(results, c))),
                int(req[c][r]["attrs"]["n"]),
            )
            for c in ctrls
        }
        if "formula" in a:
            titles[r] = _wrapped(f"{r}: {a['formula']}")
            units[r] = _formula_unit(monitors[r]) if r in monitors else ""
        else:
            units[r] = METRIC_UNITS.get(r, "")
            titles[r] = (
                f"{r} ≤ {float(a['limit']):g}{f' {units[r]}' if units[r] else ''}: ρ = limit − {r}"
            )
    figs = [
        FigureSpec(
            "requirements_rho",
            "The robustness ρ of every Monte Carlo sample, per requirement: the share of "
            "samples with ρ ≤ x (ρ of a formula, limit − metric of a limit); a sample fails "
            "where ρ < 0 (left of the dashed line) or where its status is not ok (drawn at "
            "−∞), as the legend counts.",
            lambda: plots.plot_rho_distributions(rho, titles, units, counts=counts),
            wide=True,
        )
    ]
    panels = _worst_panels(req, results, ctrls, [r for r, _ in labels], monitors)
    if panels:
        figs.append(
            FigureSpec(
                "requirements_worst",
                "The worst sample of each formula requirement under each controller (the "
                "lowest ρ; a sample that did not finish ok first), re-simulated at the "
                "control rate: the signals its formula reads, its thresholds dashed, and "
                "shaded the control periods where the formula is violated (docs/model.md "
                "§16, “Where a formula is violated”).",
                lambda: plots.plot_worst_violations(panels),
                wide=True,
            )
        )
    return figs


def _worst_panels(req, results, ctrls, names, monitors) -> list[list[dict | None]]:
    from ductjax.engine.violations import WORST, intervals, thresholds
    from ductjax.figures.plots import label_of
    from ductjax.model.metrics import STATUS_OK
    from ductjax.model.signals import units

    dt = float(results.config.time.control_dt)
    panels = []
    for r in names:
        row: list[dict | None] = []
        for c in ctrls:
            w = req[c][r].get(WORST)
            if not w:
                row.append(None)
                continue
            k = int(w["attrs"]["sample"])
            sig = {s: np.asarray(v) for s, v in w.items() if s not in ("attrs", "t", "violated")}
            status = int(results.metrics[c]["status"][k])
            state = "" if status == STATUS_OK else ", status not ok"
            row.append(
                {
                    "title": f"{r}: {label_of(c)}, sample {k}, ρ = {float(w['attrs']['rho']):.3g}"
                    + state,
                    "controller": c,
                    "t": np.asarray(w["t"]),
                    "real": {s: v for s, v in sig.items() if v.dtype != bool},
                    "bool": {s: v for s, v in sig.items() if v.dtype == bool},
                    "units": units(),
                    "thresholds": thresholds(monitors[r]) if r in monitors else [],
                    "intervals": intervals(w["violated"], w["t"], dt),
                }
            )
        if any(p is not None for p in row):
            panels.append(row)
    return panels


def _requirements_section(req, results, figs) -> str:
    from ductjax.engine.verdicts import ALL, certification

    ctrls, labels = stored_requirements(req)
    if not ctrls:
        return ""
    a = req["attrs"]
    conf, eps = float(a["confidence"]), float(a["target_p_fail"])
    names = [r for r, _ in labels] + [ALL]
    rows = []
    for r in names:
        cells = []
        for c in ctrls:
            v = req[c][r]["attrs"]
            state = requirement_state(v, eps)
            tag = {"certified": "<b>certified</b>", "failed": "failed"}.get(
                state, f"undecided ({certification(v)})"
            )
            cells.append(
                f"{pct(v['p_fail'], 3)} [{pct(v['p_fail_lo'], 3)}, {pct(v['p_fail_hi'], 3)}] "
                f"({count(v['n_fail'])} of {count(v['n'])}): {tag}"
            )
        label = "any of them" if r == ALL else dict(labels)[r]
        rows.append([label, *cells])
    n0 = int(req[ctrls[0]][ALL]["attrs"]["n_zero_fail"])
    paired = []
    for c, reqs in ((c, req.get("paired", {}).get(c)) for c in ctrls[1:]):
        if reqs:
            paired.append(
                [swatch(c)]
                + [
                    f"{count(reqs[r]['attrs']['n_only_baseline_fails'])} / "
                    f"{count(reqs[r]['attrs']['n_only_controller_fails'])}, p = "
                    f"{num(reqs[r]['attrs']['mcnemar_p'])}"
                    for r in names
                ]
            )
    paired_html = ""
    if paired:
        paired_html = (
            f'<p class="note">Paired against {swatch(ctrls[0])} on the same samples: failed '
            f"only by {esc(ctrls[0])} / only by the controller, and the exact McNemar "
            "p-value of that split.</p>\n" + table(["controller", *(esc(r) for r in names)], paired)
        )
    note = (
        f'<p class="note">p_fail [exact {100 * conf:g}% Clopper–Pearson interval]: the share of '
        "samples that exceed the limit, or whose robustness ρ of a formula is below 0 (a "
        "sample that did not finish ok fails all). "
        f"<i>Certified</i>: the one-sided {100 * conf:g}% upper bound is below the target "
        f"p_fail = {pct(eps, 3)} (with no failure that takes {n0} samples); <i>failed</i>: the "
        "interval lies above the target; <i>undecided</i>: neither.</p>"
    )
    return section(
        "Requirement verdicts",
        note,
        table(["requirement", *(swatch(c) for c in ctrls)], rows, id="requirements"),
        paired_html,
        figs=figs,
    )


def _requirements_findings(req, results) -> list[Finding]:
    from ductjax.engine.verdicts import ALL
    from ductjax.figures.plots import label_of

    ctrls, labels = stored_requirements(req)
    if not ctrls:
        return []
    a = req["attrs"]
    conf, eps = float(a["confidence"]), float(a["target_p_fail"])
    v = {c: req[c][ALL]["attrs"] for c in ctrls}
    state = {c: requirement_state(v[c], eps) for c in ctrls}
    # a formula by its name only: the section below gives it whole
    first = req[ctrls[0]]
    reqs = ", ".join(esc(r) if "formula" in first[r]["attrs"] else label for r, label in labels)

    def rate(c: str) -> str:
        return (
            f"{esc(label_of(c))} {pct(v[c]['p_fail'])} "
            f"[{pct(v[c]['p_fail_lo'])}, {pct(v[c]['p_fail_hi'])}]"
        )

    if any(s == "certified" for s in state.values()):
        ok = [c for c in ctrls if state[c] == "certified"]
        verdict = "<b>certified</b>: " + ", ".join(esc(label_of(c)) for c in ok) + " meets them"
    elif all(s == "failed" for s in state.values()):
        verdict = "<b>failed</b>: no controller meets them"
    else:
        more = [
            f"{esc(label_of(c))} needs +{count(v[c]['n_more'])} samples"
            for c in ctrls
            if state[c] == "undecided" and int(v[c]["n_more"]) > 0
        ]
        verdict = "<b>undecided</b>" + (": " + "; ".join(more) if more else "")
    return [
        Finding(
            "requirements",
            f"Requirements ({reqs}; p_fail below {pct(eps, 3)} at {100 * conf:g}% confidence): "
            f"{verdict}. Share of runs that break one: " + "; ".join(map(rate, ctrls)) + ".",
        )
    ]


def _requirements_config(req, results, text: str) -> str:
    """The stored config text, with its [requirements] table replaced by the limits of the
    file's /requirements when they differ: ``ductjax verify`` with other limits rewrites the
    verdicts but not the run's config, and the page must show what its verdicts judged."""
    from ductjax.model.config import RequirementsSection

    _, limits = stored_limits(req)
    if not limits:
        return text
    a = req.get("attrs", {})
    stored = RequirementsSection(
        limits=limits,
        formulas=results.config.requirements.formulas,
        confidence=float(a.get("confidence", results.config.requirements.confidence)),
        target_p_fail=float(a.get("target_p_fail", results.config.requirements.target_p_fail)),
    )
    if stored == results.config.requirements:
        return text
    pattern = r"^\[requirements\]\n(?:[^\[\n].*\n|\n)*"  # to the next table's header
    new = re.search(
        pattern, dataclasses.replace(results.config, requirements=stored).to_toml(), re.M
    )
    note = (
        "# the limits of /requirements, which the verdicts above were computed with "
        "(ductjax verify), not the run's\n"
    )
    block = note + new.group(0).rstrip("\n") + "\n\n"
    if re.search(pattern, text, re.M):
        return re.sub(pattern, lambda _: block, text, count=1, flags=re.M)
    at = re.search(r"^\[rare\]\n", text, re.M)  # the table after [requirements]
    return (
        text[: at.start()] + block + text[at.start() :]
        if at
        else text.rstrip("\n") + "\n\n" + block
    )


register(
    View(
        "requirements",
        "Requirement verdicts",
        read=lambda results: results.requirements,
        figures=_requirements_figures,
        section=_requirements_section,
        findings=_requirements_findings,
        config_text=_requirements_config,
        order=10,
    )
)


# ----------------------------------------------------------------------------------------
# /summary (with /metrics, /errors and /samples)


def _summary_figures(summary, results) -> list[FigureSpec]:
    from ductjax.figures import plots
    from ductjax.model.params import units

    out: list[FigureSpec] = []
    ctrls = [c for c in results.controllers if c in results.metrics]
    ok = {c: _ok(results, c) for c in ctrls}
    ctrls = [c for c in ctrls if ok[c].any()]  # a controller with no ok sample has no curve
    if not ctrls:
        return out
    shown = {m: display_unit(_unit(m)) for m in DISTRIBUTION_METRICS}
    values = {
        c: {m: results.metrics[c][m][ok[c]] * shown[m][1] for m in DISTRIBUTION_METRICS}
        for c in ctrls
    }
    medians = {
        c: {
            m: shown[m][1] * v
            for m in DISTRIBUTION_METRICS
            if (v := summary.get(c, {}).get(m, {}).get("p50")) is not None
        }
        for c in ctrls
    }
    out.append(
        FigureSpec(
            "mc_distributions",
            "Empirical CDFs of pos_rms, pos_ss and pos_max over the Monte Carlo samples that "
            "finished ok; a curve further left is better, and the dotted lines mark the medians.",
            lambda: plots.plot_metric_ecdfs(values, medians, {m: u for m, (u, _) in shown.items()}),
            wide=True,
        )
    )
    err = {c: results.errors[c][ok[c]] for c in ctrls if c in results.errors}
    err = {c: e for c, e in err.items() if len(e)}
    if err:
        bands = {c: tuple(1e3 * np.nanpercentile(e, [5, 50, 95], axis=0)) for c, e in err.items()}
        t = results.kept_times(next(iter(err.values())).shape[1])
        out.append(
            FigureSpec(
                "mc_error_band",
                "Position error e_pos over time: the median (line) and the 5th–95th percentile "
                "band (shaded, hatched and edged in the controller's colour) across all Monte "
                "Carlo samples that finished ok.",
                lambda: plots.plot_error_band(t, bands, unit="mm"),
            )
        )
    if results.samples:
        u, k = shown["pos_rms"]
        pos = {c: np.where(ok[c], k * results.metrics[c]["pos_rms"], np.nan) for c in ctrls}
        samples = dict(sorted(results.samples.items()))
        out.append(
            FigureSpec(
                "mc_pos_rms_vs_parameters",
                "pos_rms of every sample against each uncertain plant parameter, every controller "
                "on the same draws: a trend shows which uncertainty drives the tracking error.",
                lambda: plots.plot_metric_vs_parameters(
                    samples, pos, "pos_rms", metric_unit=u, param_units=units()
                ),
                wide=True,
            )
        )
    return out


def _summary_holds(summary, results) -> str:
    names = ", ".join(u.name for u in results.config.uncertainty)
    what = f"the uncertain plant ({names})" if names else "the disturbance alone"
    n = results.attrs.get("n_samples", 0)
    return f"{n} Monte Carlo samples of {what} on common random numbers"


def _n_ok(ms: Mapping[str, Mapping]) -> Any:
    return next(iter(ms.values()))["n_ok"] if ms else 0


def _summary_section(summary, results, figs) -> str:
    ctrls = results.in_order(summary)
    n = results.attrs.get("n_samples", "?")
    head1 = "".join(
        f'<th colspan="3">{swatch(c)} (n_ok = {count(_n_ok(summary[c]))} of {count(n)})</th>'
        for c in ctrls
    )
    head2 = "<th>mean [95% CI]</th><th>p50</th><th>p95</th>" * len(ctrls)
    present = {m for c in ctrls for m in summary[c]}
    rows = []
    for m in _metrics_shown(results, present):
        cells = []
        for c in ctrls:
            s = summary[c].get(m)
            if s is None:
                cells.append("<td></td>" * 3)
                continue
            cells.append(
                f"<td>{_shown(m, s['mean'])} [{_shown(m, s['ci95_lo'])}, "
                f"{_shown(m, s['ci95_hi'])}]</td><td>{_shown(m, s['p50'])}</td>"
                f"<td>{_shown(m, s['p95'])}</td>"
            )
        cls = ' class="key"' if m in DISTRIBUTION_METRICS else ""
        rows.append(f'<tr{cls}><td class="name">{_head(m)}</td>{"".join(cells)}</tr>')
    note = ""
    if "ci_method" in results.attrs:  # Sobol sampling: intervals from the scrambles
        note = (
            f'<p class="note">Sampling: {esc(results.attrs.get("sampling"))}; the CIs are '
            f"{esc(results.attrs['ci_method'])}, not bootstraps (quasi-random samples are not "
            "independent).</p>\n"
        )
    body = (
        note + '<table id="summary">\n'
        f'<tr><th class="name" rowspan="2">metric [unit]</th>{head1}</tr>\n<tr>{head2}</tr>\n'
        + "\n".join(rows)
        + "\n</table>"
    )
    return section("Monte Carlo summary", body, figs=figs)


def _pair_stats(results, a: str, b: str, m: str) -> dict[str, float] | None:
    """Statistics of a − b in metric ``m`` per sample: the stored /summary/paired when one of
    them is the baseline, computed here from /metrics otherwise (a seeded bootstrap)."""
    base = results.controllers[0] if results.controllers else None
    if a == base and m in results.paired.get(b, {}):
        return dict(results.paired[b][m])
    if b == base and m in results.paired.get(a, {}):
        s = results.paired[a][m]
        n = s.get("n_ok", 0)
        return {
            "mean": -s["mean"],
            "ci95_lo": -s["ci95_hi"],
            "ci95_hi": -s["ci95_lo"],
            # the share where a is lower (ties are neither's)
            "win_rate": s["win_rate"],
            "n_ok": n,
            "b_lower": False,
        }
    if a in results.metrics and b in results.metrics:
        from ductjax.base.stats import paired_difference

        ok = _ok(results, a) & _ok(results, b)
        return paired_difference(
            results.metrics[a][m], results.metrics[b][m], ok, rng=np.random.default_rng(0)
        )
    return None


def _summary_findings(summary, results) -> list[Finding]:
    from ductjax.figures.plots import label_of

    m = RANK_METRIC
    means = {c: s[m]["mean"] for c in results.in_order(summary) if m in (s := summary[c])}
    means = {c: v for c, v in means.items() if np.isfinite(v)}
    if not means:
        return []
    ranked = sorted(means, key=means.get)
    best = ranked[0]
    b = esc(label_of(best))
    if len(ranked) == 1:
        s = summary[best][m]
        return [
            Finding(
                "best",
                f"One controller, {swatch(best)}: mean {m} {qty(s['mean'], _unit(m))} "
                f"(95% CI [{qty(s['ci95_lo'], _unit(m))}, {qty(s['ci95_hi'], _unit(m))}]), "
                f"p95 {qty(s['p95'], _unit(m))}; nothing to compare it with.",
            )
        ]
    nxt = ranked[1]
    p = _pair_stats(results, nxt, best, m)  # next − best: positive when best is lower
    u = _unit(m)
    d = means[nxt] - means[best]
    rel = f" ({pct(d / means[nxt])})" if means[nxt] else ""
    others = (
        f" ({len(ranked)} controllers; the worst, {esc(label_of(ranked[-1]))}, "
        f"{qty(means[ranked[-1]], u)})"
        if len(ranked) > 2
        else ""
    )
    if p is None or not p.get("n_ok"):
        return [
            Finding(
                "best",
                f"Best in mean {m}: <b>{b}</b>, {qty(means[best], u)}, {qty(d, u)}{rel} below "
                f"{esc(label_of(nxt))} (no paired samples to compare){others}.",
            )
        ]
    lo, hi = p["ci95_lo"], p["ci95_hi"]
    ci = f"paired 95% CI [{qty(lo, u)}, {qty(hi, u)}]"
    # by how much: on the samples both finished ok, the ones the paired CI is of (the two
    # means above may be over different samples when some runs failed)
    d = p["mean"]
    both = _ok(results, nxt) & _ok(results, best)
    base = float(np.mean(np.asarray(results.metrics[nxt][m])[both]))
    rel = f" ({pct(d / base)})" if base else ""
    if lo > 0:
        win = p["win_rate"] if p.get("b_lower", True) else 1 - p["win_rate"]
        text = (
            f"Best: <b>{swatch(best)}</b>, mean {m} {qty(means[best], u)}: {qty(d, u)}{rel} lower "
            f"than {esc(label_of(nxt))}, the next best, on the samples both finished ok ({ci}; "
            f"lower in {pct(win)} of the {count(p['n_ok'])} paired samples){others}."
        )
    else:
        text = (
            f"No clear best in mean {m}: {b} {qty(means[best], u)} and {esc(label_of(nxt))} "
            f"{qty(means[nxt], u)} ({ci} of the difference includes 0){others}."
        )
    return [Finding("best", text)]


register(
    View(
        "summary",
        "Monte Carlo summary",
        read=lambda results: results.summary,
        figures=_summary_figures,
        section=_summary_section,
        findings=_summary_findings,
        holds=_summary_holds,
        order=50,
    )
)


# ----------------------------------------------------------------------------------------
# /summary/paired


def headline(
    summary: Mapping,
    paired: Mapping,
    metric: str = "pos_rms",
    *,
    unit: str = "m",
    baseline: str | None = None,
) -> str:
    """Which controller is more robust in ``metric`` than the baseline and by how much, one or
    two sentences per compared controller, from /summary and /summary/paired.

    Args:
        summary: controller -> metric -> stats.
        paired: controller -> metric -> stats of baseline − controller.
        baseline: the baseline's name; by default the controller of ``summary`` that is not
            in ``paired``.
    """
    if baseline is None:
        baseline = next((c for c in summary if c not in paired), "baseline")
    return " ".join(_headline_pair(summary, paired[c], baseline, c, metric, unit) for c in paired)


def _headline_pair(
    summary: Mapping, paired: Mapping, a: str, b: str, metric: str, unit: str
) -> str:
    from ductjax.figures.plots import label_of

    p = paired.get(metric)
    if not p or not p.get("n_ok"):
        return f"No paired {a} / {b} samples finished ok: no comparison of {metric}."
    d, lo, hi, win, n = p["mean"], p["ci95_lo"], p["ci95_hi"], p["win_rate"], int(p["n_ok"])
    ci = f"95% CI of the difference [{qty(lo, unit)}, {qty(hi, unit)}]"
    if lo > 0 or hi < 0:
        better, worse = (b, a) if lo > 0 else (a, b)
        base = summary.get(worse, {}).get(metric, {}).get("mean")
        rel = f"{100 * abs(d) / base:.0f}% less than {label_of(worse)}'s mean; " if base else ""
        text = (
            f"{label_of(better)} is more robust: its {metric} is lower by "
            f"{qty(abs(d), unit)} on average ({rel}{ci}); {label_of(b)} is lower in "
            f"{100 * win:.0f}% of the {n} paired samples."
        )
    else:
        text = (
            f"No clear difference in {metric}: the mean paired difference {a} − {b} is "
            f"{qty(d, unit)} ({ci} contains 0); {label_of(b)} is lower in "
            f"{100 * win:.0f}% of the {n} paired samples."
        )
    p95 = [summary.get(c, {}).get(metric, {}).get("p95") for c in (a, b)]
    if None not in p95:
        text += (
            f" The 95th percentile of {metric} is {qty(p95[0], unit)} for {label_of(a)} "
            f"and {qty(p95[1], unit)} for {label_of(b)}."
        )
    return text


def _compared(results, paired) -> list[str]:
    return [c for c in results.controllers[1:] if c in paired]


def _paired_figures(paired, results) -> list[FigureSpec]:
    from ductjax.figures import plots

    out = []
    base = results.controllers[0] if results.controllers else None
    compared = _compared(results, paired)
    if base not in results.metrics:
        return out
    for c in compared:
        if c not in results.metrics:
            continue
        both = _ok(results, base) & _ok(results, c)
        if not both.any():
            continue
        a, b, stats = results.metrics[base], results.metrics[c], paired[c]
        shown = {m: display_unit(_unit(m)) for m in DISTRIBUTION_METRICS if m in stats}
        diffs = {m: k * (a[m] - b[m])[both] for m, (_, k) in shown.items()}
        scaled = {
            m: {
                k: (v * f if k in ("mean", "ci95_lo", "ci95_hi") else v)
                for k, v in stats[m].items()
            }
            for m, (_, f) in shown.items()
        }
        if diffs:
            out.append(
                FigureSpec(
                    # one comparison keeps the name it always had
                    "mc_paired_difference" if len(compared) == 1 else f"mc_paired_difference_{c}",
                    f"Per-sample difference {plots.label_of(base)} − {plots.label_of(c)} on the "
                    f"same plant and disturbance (common random numbers): positive means "
                    f"{plots.label_of(c)} is better; the band is the 95% bootstrap CI of the mean.",
                    lambda diffs=diffs, s=scaled, c=c, u=shown: plots.plot_paired_differences(
                        diffs, s, {m: x for m, (x, _) in u.items()}, names=(base, c)
                    ),
                    wide=True,
                )
            )
    return out


def _paired_section(paired, results, figs) -> str:
    from ductjax.figures.plots import label_of

    a = results.controllers[0]
    parts = []
    for b in _compared(results, paired):
        rows, keys = [], []
        for m in _metrics_shown(results, paired[b]):
            s = paired[b][m]
            if s["ci95_lo"] > 0:
                verdict = f"{esc(label_of(b))} lower"
            elif s["ci95_hi"] < 0:
                verdict = f"{esc(label_of(a))} lower"
            else:
                verdict = "no clear difference"
            if m in DISTRIBUTION_METRICS:
                keys.append(len(rows))
            rows.append(
                [
                    _head(m),
                    _shown(m, s["mean"]),
                    f"[{_shown(m, s['ci95_lo'])}, {_shown(m, s['ci95_hi'])}]",
                    pct(s["win_rate"], 3),
                    count(s.get("n_ok", "")),
                    f'<span class="name">{verdict}</span>',
                ]
            )
        mine = [f for f in figs if f'id="mc_paired_difference_{b}"' in f] or (
            figs if len(_compared(results, paired)) == 1 else []
        )
        parts.append(
            section(
                f"Paired comparison: {label_of(a)} − {label_of(b)}",
                '<p class="note">Per sample, on the same plant parameters and disturbance '
                f"(common random numbers); positive means {esc(label_of(b))} has the lower "
                f"value. Win rate: the share of samples where {esc(label_of(b))} is lower.</p>",
                table(
                    [
                        "metric [unit]",
                        "mean difference",
                        "95% CI",
                        "win rate",
                        "n_ok",
                        "verdict",
                    ],
                    rows,
                    keys=keys,
                ),
                figs=mine,
                lead=esc(_headline_pair(results.summary, paired[b], a, b, RANK_METRIC, "m")),
            )
        )
    return "\n".join(parts)


register(
    View(
        "paired",
        "Paired comparison",
        read=lambda results: results.paired,
        figures=_paired_figures,
        section=_paired_section,
        order=55,
    )
)


# ----------------------------------------------------------------------------------------
# /nominal

_CAPTIONS = {
    "fig6a_trajectory": "Fig. 6a: the reference path and each controller's path at nominal "
    "parameters.",
    "fig6b_velocity_error": "Fig. 6b: velocity errors v_c1 − v and v_c2 − ω of the nominal run.",
    "fig6c_posture_angle": "Fig. 6c: heading φ of each controller against the reference "
    "heading φ_r, nominal run.",
    "fig6d_motor_torque": "Fig. 6d: right and left motor torques of the nominal run.",
    "fig7_position_error": "Fig. 7: position error e_pos of the nominal run.",
}


def _nominal_figures(nominal, results) -> list[FigureSpec]:
    from ductjax.figures import plots

    runs = {c: r["signals"] for c, r in nominal.items()}
    return [
        FigureSpec(name, _CAPTIONS.get(name, name), lambda fn=fn: fn(runs))
        for name, fn in plots.NOMINAL_FIGURES.items()
    ]


def _nominal_section(nominal, results, figs) -> str:
    from ductjax.model.metrics import STATUS_OK, VALUE
    from ductjax.model.metrics import names as declared

    ctrls = results.in_order(nominal)
    # the declared metrics the file holds (one written before a metric existed lacks it)
    names = [
        m
        for m in declared(kind=VALUE)
        if meaningful(m, results.config) and any(m in nominal[c]["metrics"] for c in ctrls)
    ]
    rows = [
        [_head(m), *(_shown(m, nominal[c]["metrics"].get(m, "")) for c in ctrls)] for m in names
    ]
    bad = [c for c in ctrls if int(nominal[c]["metrics"].get("status", STATUS_OK)) != STATUS_OK]
    if bad:
        rows.append(["status", *(num(nominal[c]["metrics"].get("status")) for c in ctrls)])
    return section(
        "Nominal run",
        '<p class="note">Every controller at the nominal plant parameters, disturbance on.</p>',
        table(["metric [unit]", *(swatch(c) for c in ctrls)], rows, id="nominal"),
        figs=figs,
    )


def _nominal_findings(nominal, results) -> list[Finding]:
    from ductjax.figures.plots import label_of

    nom = {c: r["metrics"].get(RANK_METRIC) for c, r in nominal.items()}
    if not nom or None in nom.values():
        return []
    vals = ", ".join(f"{qty(v, _unit(RANK_METRIC))} for {esc(label_of(c))}" for c, v in nom.items())
    return [
        Finding(
            "best",
            f"Nominal run only: {RANK_METRIC} is {vals}. Run a Monte Carlo study for robustness.",
        )
    ]


register(
    View(
        "nominal",
        "Nominal run",
        read=lambda results: results.nominal,
        figures=_nominal_figures,
        section=_nominal_section,
        findings=_nominal_findings,
        holds="the nominal run",
        order=100,
    )
)
