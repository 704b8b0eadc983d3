"""The figures and the one self-contained HTML page of a results file (``ductjax report``).

The report reads the results file only (docs/results-format.md); nothing is re-simulated. This module turns
the stored arrays into the data each figure needs (ok-sample masks, percentile bands, paired
differences, means of |gradient|), hands it to :mod:`ductjax.plots`, and fills
``templates/report.html``. Groups written by other commands (``/sensitivity``, ``/tuning``,
``/gsa``) are drawn where present and skipped, piece by piece, where not.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from ductjax.config import StudyError

__all__ = [
    "FORMATS",
    "write_report",
    "write_figures_and_page",
    "report_figures",
    "headline",
    "report_is_current",
    "draw_in_processes",
]

FORMATS = ("png", "pdf", "svg")
#: the metrics whose distributions and paired differences are drawn
DISTRIBUTION_METRICS = ("pos_rms", "pos_ss", "pos_max")
_MIME = {"png": "image/png", "svg": "image/svg+xml"}


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """One figure of the report: its file stem, a one-sentence caption and how to draw it."""

    name: str
    caption: str
    draw: Callable[[], Any]
    wide: bool = False


# ----------------------------------------------------------------------------------------
# Data for the figures


def _ok(results, controller: str) -> np.ndarray:
    from ductjax.metrics import STATUS_OK

    return np.asarray(results.metrics[controller]["status"]) == STATUS_OK


def _kept_times(results, k: int) -> np.ndarray:
    """[K] times [s] of the kept steps: the nominal run's, or rebuilt from the config."""
    return results.kept_times(k)


def _groups(tree: Mapping[str, Any] | None) -> dict[str, dict]:
    """The per-controller sub-groups of an extra group (its "attrs" entry left out)."""
    return {k: v for k, v in (tree or {}).items() if k != "attrs" and isinstance(v, Mapping)}


def _history(g: Mapping[str, Any]) -> np.ndarray | None:
    """The per-step objective of a /tuning/<controller> group, under whichever name it has."""
    for k in ("history", "history_J", "objective", "loss"):
        if k in g and np.ndim(g[k]) == 1:
            return np.asarray(g[k], float)
    for k, v in g.items():
        if k.startswith("history") and not isinstance(v, Mapping) and np.ndim(v) == 1:
            return np.asarray(v, float)
    return None


def _mc_figures(results) -> list[FigureSpec]:
    from ductjax import plots
    from ductjax.metrics import METRIC_UNITS
    from ductjax.params import units

    out: list[FigureSpec] = []
    ctrls = [c for c in results.controllers if c in results.metrics]
    if not ctrls:
        return out
    ok = {c: _ok(results, c) for c in ctrls}
    ctrls = [c for c in ctrls if ok[c].any()]  # a controller with no ok sample has no curve
    if not ctrls:
        return out
    values = {c: {m: results.metrics[c][m][ok[c]] for m in DISTRIBUTION_METRICS} for c in ctrls}
    medians = {
        c: {m: results.summary.get(c, {}).get(m, {}).get("p50") for m in DISTRIBUTION_METRICS}
        for c in ctrls
    }
    medians = {c: {m: v for m, v in ms.items() if v is not None} for c, ms in medians.items()}
    out.append(
        FigureSpec(
            "mc_distributions",
            "Empirical CDFs of pos_rms, pos_ss and pos_max over the Monte Carlo samples that "
            "finished ok; a curve further left is better, and the dotted lines mark the medians.",
            lambda: plots.plot_metric_ecdfs(values, medians, METRIC_UNITS),
            wide=True,
        )
    )

    base = results.controllers[0] if results.controllers else None
    compared = [c for c in results.controllers[1:] if c in results.paired]
    for c in compared:
        if base not in ctrls or c not in ctrls or not (ok[base] & ok[c]).any():
            continue
        both = ok[base] & ok[c]
        a, b, stats = results.metrics[base], results.metrics[c], results.paired[c]
        diffs = {m: (a[m] - b[m])[both] for m in DISTRIBUTION_METRICS if m in stats}
        if diffs:
            out.append(
                FigureSpec(
                    # one comparison keeps the name it always had
                    "mc_paired_difference" if len(compared) == 1 else f"mc_paired_difference_{c}",
                    f"Per-sample difference {plots.label_of(base)} − {plots.label_of(c)} on the "
                    f"same plant and disturbance (common random numbers): positive means "
                    f"{plots.label_of(c)} is better; the band is the 95% bootstrap CI of the mean.",
                    lambda diffs=diffs, stats=stats, c=c: plots.plot_paired_differences(
                        diffs, stats, METRIC_UNITS, (base, c)
                    ),
                    wide=True,
                )
            )

    err = {c: results.errors[c][ok[c]] for c in ctrls if c in results.errors}
    err = {c: e for c, e in err.items() if len(e)}
    if err:
        bands = {c: tuple(np.nanpercentile(e, [5, 50, 95], axis=0)) for c, e in err.items()}
        t = _kept_times(results, next(iter(err.values())).shape[1])
        out.append(
            FigureSpec(
                "mc_error_band",
                "Position error e_pos over time: the median (line) and the 5th–95th percentile "
                "band (shaded) across all Monte Carlo samples that finished ok.",
                lambda: plots.plot_error_band(t, bands),
            )
        )

    if results.samples:
        pos = {c: np.where(ok[c], results.metrics[c]["pos_rms"], np.nan) for c in ctrls}
        samples = dict(sorted(results.samples.items()))
        out.append(
            FigureSpec(
                "mc_pos_rms_vs_parameters",
                "pos_rms of every sample against each uncertain plant parameter, every controller "
                "on the same draws: a trend shows which uncertainty drives the tracking error.",
                lambda: plots.plot_metric_vs_parameters(
                    samples, pos, "pos_rms", METRIC_UNITS["pos_rms"], units()
                ),
                wide=True,
            )
        )
    return out


def _stored_limits(req: Mapping[str, Any]) -> tuple[list[str], tuple[tuple[str, float], ...]]:
    """(controllers, ((metric, limit), ...)) of a /requirements tree."""
    from ductjax.verdicts import ALL

    attrs = req.get("attrs", {})
    ctrls = [str(c) for c in attrs.get("controllers", [])]
    names = [str(r) for r in attrs.get("requirements", []) if str(r) != ALL]
    if ctrls:  # the scalar limits only: a formula (docs/model.md §16) has no metric to sweep
        names = [r for r in names if "formula" not in req[ctrls[0]][r]["attrs"]]
    if not ctrls or not names:
        return [], ()
    return ctrls, tuple((r, float(req[ctrls[0]][r]["attrs"]["limit"])) for r in names)


def _requirements_figures(results) -> list[FigureSpec]:
    from ductjax import plots
    from ductjax.metrics import METRIC_UNITS
    from ductjax.verdicts import exceedance_curves

    req = results.requirements
    ctrls, limits = _stored_limits(req)
    ctrls = [c for c in ctrls if c in results.metrics]
    if not ctrls or not limits:
        return []
    conf = float(req["attrs"]["confidence"])
    eps = float(req["attrs"]["target_p_fail"])
    curves = exceedance_curves({c: results.metrics[c] for c in ctrls}, limits, conf)
    return [
        FigureSpec(
            "requirements_p_fail",
            "p_fail against the limit: for every limit x, the share of Monte Carlo samples whose "
            f"metric exceeds x, with its exact {100 * conf:g}% Clopper–Pearson band; the dashed "
            "line is the study's limit (the verdict table reads the curves there), the dotted one "
            "the target p_fail.",
            lambda: plots.plot_p_fail_vs_limit(curves, METRIC_UNITS, conf, eps),
            wide=True,
        )
    ]


def _rare_figures(results) -> list[FigureSpec]:
    """P(fail) against the limit from /rare, with plain Monte Carlo where the file has it.

    The limit state is g = max_r metric_r / limit_r − 1, so P(g > x) is P(fail) when every
    limit is scaled by 1 + x: with one requirement the x axis is that requirement's limit,
    with several it is the factor on every limit (docs/model.md, "Rare failures")."""
    from ductjax import plots
    from ductjax.verdicts import ALL, clopper_pearson, margins

    tree = results.extra.get("rare")
    if not tree:
        return []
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
            lambda: plots.plot_rare_p_fail_curve(curves, xlabel, scale, conf),
            wide=True,
        )
    ]


def _sensitivity_figures(tree: Mapping[str, Any] | None) -> list[FigureSpec]:
    from ductjax import plots
    from ductjax.metrics import METRIC_UNITS
    from ductjax.params import units

    out: list[FigureSpec] = []
    mean_abs: dict[str, dict[str, float]] = {}
    metric = "pos_rms"
    for c, g in _groups(tree).items():
        metric = str(g.get("attrs", {}).get("metric", metric))
        if "gain_names" in g and "elasticity" in g:
            names, e = list(g["gain_names"]), np.asarray(g["elasticity"], float)
            out.append(
                FigureSpec(
                    f"sensitivity_elasticity_{c}",
                    f"Gain elasticities g·∂J/∂g / J of {plots.label_of(c)} (J = mean {metric} over "
                    "the samples): a bar of 0.1 means a 1% larger gain changes J by 0.1%.",
                    lambda names=names, e=e, c=c, metric=metric: plots.plot_elasticity_tornado(
                        names, e, c, metric
                    ),
                )
            )
        grads = g.get("param_grad")
        if isinstance(grads, Mapping):
            mean_abs[c] = {
                p: float(np.nanmean(np.abs(v)))
                for p, v in grads.items()
                if p != "attrs" and np.size(v)
            }
    if mean_abs:
        unit = METRIC_UNITS.get(metric, "")
        out.append(
            FigureSpec(
                "sensitivity_param_grad",
                f"Mean over samples of |∂{metric}/∂parameter| for each uncertain plant parameter "
                "(log scale; each row has its own unit).",
                lambda: plots.plot_param_grad_bars(mean_abs, metric, unit, units()),
            )
        )
    return out


def _tuning_figures(tree: Mapping[str, Any] | None, metric: str) -> list[FigureSpec]:
    from ductjax import plots
    from ductjax.metrics import METRIC_UNITS

    hist = {c: h for c, g in _groups(tree).items() if (h := _history(g)) is not None and len(h)}
    if not hist:
        return []
    return [
        FigureSpec(
            "tuning_history",
            "The robust tuning objective (mean + λ·CVaR of the metric on the training samples) "
            "at each optimiser step.",
            lambda: plots.plot_tuning_history(hist, metric, METRIC_UNITS.get(metric, "")),
        )
    ]


def _gsa_figures(tree: Mapping[str, Any] | None) -> list[FigureSpec]:
    from ductjax import plots

    idx = {}
    for c, g in _groups(tree).items():
        if all(k in g for k in ("names", "S1", "ST")):
            n = len(g["names"])
            idx[c] = {
                k: np.asarray(g.get(k, np.zeros(n)), float)
                for k in ("S1", "S1_conf", "ST", "ST_conf")
            } | {"names": list(g["names"])}
    if not idx:
        return []
    metric = str((tree or {}).get("attrs", {}).get("metric", "pos_rms"))
    return [
        FigureSpec(
            "gsa_sobol",
            f"Sobol first-order (S1) and total (ST) indices of {metric} for each uncertain "
            "parameter, with their confidence intervals: the share of the variance each explains.",
            lambda: plots.plot_sobol_indices(idx, metric),
            wide=True,
        )
    ]


def group_figures(
    name: str, tree: Mapping[str, Any], out_dir: str | os.PathLike, fmt: str = "png"
) -> list[Path]:
    """Write the figures of one optional group ("sensitivity" or "tuning") on their own, for
    the commands that compute that group; the report draws the same ones."""

    if name == "sensitivity":
        specs = _sensitivity_figures(tree)
    elif name == "tuning":
        metric = next(
            (str(g.get("attrs", {}).get("metric", "pos_rms")) for g in _groups(tree).values()),
            "pos_rms",
        )
        specs = _tuning_figures(tree, metric)
    else:
        raise ValueError(name)
    return _save_figures(specs, Path(out_dir), fmt)


def _worst_case_figures(results) -> list[FigureSpec]:
    """The worst-case trajectories (``/worst_case/<c>/signals``, docs/model.md §13) against
    the nominal run; none when no controller's group stores its signals."""
    from ductjax import plots

    worst = {
        c: g["signals"]
        for c, g in _groups(results.extra.get("worst_case")).items()
        if isinstance(g.get("signals"), Mapping)
    }
    if not worst:
        return []
    nominal = {c: results.nominal[c]["signals"] for c in worst if c in results.nominal}
    metric = next(
        str(g["attrs"].get("metric", ""))
        for c, g in _groups(results.extra["worst_case"]).items()
        if c in worst
    )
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


def report_figures(results) -> list[FigureSpec]:
    """Every figure the results file supports, in report order (nothing drawn yet)."""
    from ductjax import plots

    runs = {c: r["signals"] for c, r in results.nominal.items()}
    captions = {
        "fig6a_trajectory": "Fig. 6a: the reference path and each controller's path at nominal "
        "parameters.",
        "fig6b_velocity_error": "Fig. 6b: velocity errors v_c1 − v and v_c2 − ω of the nominal "
        "run.",
        "fig6c_posture_angle": "Fig. 6c: heading φ of each controller against the reference "
        "heading φ_r, nominal run.",
        "fig6d_motor_torque": "Fig. 6d: right and left motor torques of the nominal run.",
        "fig7_position_error": "Fig. 7: position error e_pos of the nominal run.",
    }
    # Robustness first: the page should answer "which is more robust" before scrolling.
    out = _requirements_figures(results) + _rare_figures(results) + _mc_figures(results)
    out += _sensitivity_figures(results.extra.get("sensitivity"))
    tuning = results.extra.get("tuning")
    metric = str((tuning or {}).get("attrs", {}).get("metric", results.config.tuning.metric))
    out += _tuning_figures(tuning, metric)
    out += _gsa_figures(results.extra.get("gsa"))
    out += _worst_case_figures(results)
    if runs:
        out += [
            FigureSpec(name, captions[name], lambda fn=fn: fn(runs))
            for name, fn in plots.NOMINAL_FIGURES.items()
        ]
    return out


# ----------------------------------------------------------------------------------------
# The page


def _f(v: Any) -> str:
    try:
        return f"{float(v):.4g}"
    except (TypeError, ValueError):
        return html.escape(str(v))


def _qty(v: float, unit: str) -> str:
    """A value for prose: lengths in mm, others in their own unit."""
    if unit == "m":
        return f"{1000 * v:.3g} mm"
    return f"{v:.3g} {unit}".rstrip()


def headline(
    summary: Mapping,
    paired: Mapping,
    metric: str = "pos_rms",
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
    from ductjax.plots import label_of

    p = paired.get(metric)
    if not p or not p.get("n_ok"):
        return f"No paired {a} / {b} samples finished ok: no comparison of {metric}."
    d, lo, hi, win, n = p["mean"], p["ci95_lo"], p["ci95_hi"], p["win_rate"], int(p["n_ok"])
    ci = f"95% CI of the difference [{_qty(lo, unit)}, {_qty(hi, unit)}]"
    if lo > 0 or hi < 0:
        better, worse = (b, a) if lo > 0 else (a, b)
        base = summary.get(worse, {}).get(metric, {}).get("mean")
        rel = f"{100 * abs(d) / base:.0f}% less than {label_of(worse)}'s mean; " if base else ""
        text = (
            f"{label_of(better)} is more robust: its {metric} is lower by "
            f"{_qty(abs(d), unit)} on average ({rel}{ci}); {label_of(b)} is lower in "
            f"{100 * win:.0f}% of the {n} paired samples."
        )
    else:
        text = (
            f"No clear difference in {metric}: the mean paired difference {a} − {b} is "
            f"{_qty(d, unit)} ({ci} contains 0); {label_of(b)} is lower in "
            f"{100 * win:.0f}% of the {n} paired samples."
        )
    p95 = [summary.get(c, {}).get(metric, {}).get("p95") for c in (a, b)]
    if None not in p95:
        text += (
            f" The 95th percentile of {metric} is {_qty(p95[0], unit)} for {label_of(a)} "
            f"and {_qty(p95[1], unit)} for {label_of(b)}."
        )
    return text


def _swatch(c: str) -> str:
    from ductjax.plots import color_of, label_of

    return (
        f'<span class="swatch" style="background:{color_of(c)}"></span>{html.escape(label_of(c))}'
    )


def _verdict_table(results) -> str:
    """The requirement verdicts, controller × requirement (docs/results-format.md)."""
    from ductjax.verdicts import ALL, certification

    req = results.requirements
    ctrls, limits = _stored_limits(req)
    if not ctrls:
        return ""
    a = req["attrs"]
    conf, eps = float(a["confidence"]), float(a["target_p_fail"])
    names = [r for r, _ in limits] + [ALL]
    head = "".join(f"<th>{_swatch(c)}</th>" for c in ctrls)
    rows = []
    for r in names:
        cells = []
        for c in ctrls:
            v = req[c][r]["attrs"]
            tag = certification(v)
            tag = f"<b>{tag}</b>" if v["certified"] else tag
            cells.append(
                f"<td>{_f(v['p_fail'])} [{_f(v['p_fail_lo'])}, {_f(v['p_fail_hi'])}]"
                f" ({int(v['n_fail'])} of {int(v['n'])}); {tag}</td>"
            )
        label = "any of them" if r == ALL else f"{r} ≤ {dict(limits)[r]:g}"
        rows.append(f'<tr><td class="name">{html.escape(label)}</td>{"".join(cells)}</tr>')
    n0 = int(req[ctrls[0]][ALL]["attrs"]["n_zero_fail"])
    paired = []
    for c, reqs in ((c, req.get("paired", {}).get(c)) for c in ctrls[1:]):
        if not reqs:
            continue
        cells = "".join(
            f"<td>{int(reqs[r]['attrs']['n_only_baseline_fails'])} / "
            f"{int(reqs[r]['attrs']['n_only_controller_fails'])}, p = "
            f"{_f(reqs[r]['attrs']['mcnemar_p'])}</td>"
            for r in names
        )
        paired.append(f'<tr><td class="name">{_swatch(c)}</td>{cells}</tr>')
    paired_html = ""
    if paired:
        heads = "".join(f"<th>{html.escape(r)}</th>" for r in names)
        paired_html = (
            f'<p class="note">Paired against {_swatch(ctrls[0])} on the same samples: failed '
            f"only by {html.escape(ctrls[0])} / only by the controller, and the exact McNemar "
            'p-value of that split.</p>\n<table>\n<tr><th class="name">controller</th>'
            f"{heads}</tr>\n" + "\n".join(paired) + "\n</table>"
        )
    return (
        '<h2>Requirement verdicts</h2>\n<p class="note">p_fail [exact '
        f"{100 * conf:g}% Clopper–Pearson interval]: the share of samples that exceed the "
        "limit (a sample that did not finish ok fails all). <i>Certified</i>: the one-sided "
        f"{100 * conf:g}% upper bound is below the target p_fail = {eps:g}; with no failure "
        f'that takes {n0} samples.</p>\n<table>\n<tr><th class="name">requirement</th>'
        f"{head}</tr>\n" + "\n".join(rows) + "\n</table>\n" + paired_html
    )


def _summary_table(results) -> str:
    from ductjax.metrics import METRIC_UNITS
    from ductjax.study import SUMMARY_METRICS

    if not results.summary:
        return ""
    ctrls = results.in_order(results.summary)
    n = results.attrs.get("n_samples", "?")
    head1 = "".join(
        f'<th colspan="3">{_swatch(c)} (n_ok = {_f(_n_ok(results.summary[c]))} of {n})</th>'
        for c in ctrls
    )
    head2 = "<th>mean [95% CI]</th><th>p50</th><th>p95</th>" * len(ctrls)
    rows = []
    for m in SUMMARY_METRICS:
        cells = []
        for c in ctrls:
            s = results.summary[c].get(m)
            if s is None:
                cells.append("<td></td>" * 3)
                continue
            cells.append(
                f"<td>{_f(s['mean'])} [{_f(s['ci95_lo'])}, {_f(s['ci95_hi'])}]</td>"
                f"<td>{_f(s['p50'])}</td><td>{_f(s['p95'])}</td>"
            )
        cls = ' class="key"' if m in DISTRIBUTION_METRICS else ""
        rows.append(
            f'<tr{cls}><td class="name">{m}</td><td class="name">'
            f"{html.escape(METRIC_UNITS[m])}</td>{''.join(cells)}</tr>"
        )
    note = ""
    if "ci_method" in results.attrs:  # Sobol sampling: intervals from the scrambles
        note = (
            f'<p class="note">Sampling: {html.escape(str(results.attrs.get("sampling")))}'
            f"; the CIs are {html.escape(str(results.attrs['ci_method']))}, not "
            "bootstraps (quasi-random samples are not independent).</p>\n"
        )
    return (
        "<h2>Monte Carlo summary</h2>\n" + note + "<table>\n"
        f'<tr><th class="name" rowspan="2">metric</th><th class="name" rowspan="2">unit'
        f"</th>{head1}</tr>\n<tr>{head2}</tr>\n" + "\n".join(rows) + "\n</table>"
    )


def _n_ok(ms: Mapping[str, Mapping]) -> Any:
    return next(iter(ms.values()))["n_ok"] if ms else 0


def _paired_table(results) -> str:
    """One table per controller compared with the baseline."""
    if not results.paired:
        return ""
    a = results.controllers[0]
    return "\n".join(
        _paired_table_of(a, b, results.paired[b])
        for b in results.controllers[1:]
        if b in results.paired
    )


def _paired_table_of(a: str, b: str, paired: Mapping[str, Mapping[str, float]]) -> str:
    from ductjax.metrics import METRIC_UNITS
    from ductjax.plots import label_of
    from ductjax.study import SUMMARY_METRICS

    rows = []
    order = [m for m in SUMMARY_METRICS if m in paired]
    for m in order + sorted(set(paired) - set(order)):
        s = paired[m]
        if s["ci95_lo"] > 0:
            verdict = f"{label_of(b)} lower"
        elif s["ci95_hi"] < 0:
            verdict = f"{label_of(a)} lower"
        else:
            verdict = "no clear difference"
        cls = ' class="key"' if m in DISTRIBUTION_METRICS else ""
        unit = html.escape(METRIC_UNITS.get(m, ""))
        rows.append(
            f'<tr{cls}><td class="name">{m}</td><td class="name">{unit}</td>'
            f"<td>{_f(s['mean'])}</td><td>[{_f(s['ci95_lo'])}, {_f(s['ci95_hi'])}]</td>"
            f"<td>{100 * s['win_rate']:.1f}%</td><td>{_f(s.get('n_ok', ''))}</td>"
            f'<td class="name">{verdict}</td></tr>'
        )
    return (
        f"<h2>Paired comparison: {html.escape(label_of(a))} − {html.escape(label_of(b))}"
        '</h2>\n<p class="note">Per sample, on the same plant parameters and disturbance '
        f"(common random numbers); positive means {html.escape(label_of(b))} has the lower "
        f"value. Win rate: the share of samples where {html.escape(label_of(b))} is lower."
        '</p>\n<table>\n<tr><th class="name">metric</th><th class="name">unit</th>'
        "<th>mean difference</th><th>95% CI</th><th>win rate</th><th>n_ok</th>"
        '<th class="name">verdict</th></tr>\n' + "\n".join(rows) + "\n</table>"
    )


def _nominal_table(results) -> str:
    from ductjax.metrics import METRIC_NAMES, METRIC_UNITS

    if not results.nominal:
        return ""
    ctrls = results.in_order(results.nominal)
    head = "".join(f"<th>{_swatch(c)}</th>" for c in ctrls)
    rows = [
        f'<tr><td class="name">{m}</td><td class="name">{html.escape(METRIC_UNITS[m])}</td>'
        + "".join(f"<td>{_f(results.nominal[c]['metrics'].get(m, ''))}</td>" for c in ctrls)
        + "</tr>"
        for m in METRIC_NAMES
    ]
    return (
        '<h2>Nominal run</h2>\n<p class="note">Every controller at the nominal plant '
        'parameters, disturbance on.</p>\n<table>\n<tr><th class="name">metric</th>'
        f'<th class="name">unit</th>{head}</tr>\n' + "\n".join(rows) + "\n</table>"
    )


def _ci(v: Any, lo: Any, hi: Any) -> str:
    return f"{_f(v)} [{_f(lo)}, {_f(hi)}]"


def _attr_details(title: str, attrs: Mapping[str, Any]) -> str:
    """The scalar attributes of a group, folded away (the numbers behind a section)."""
    rows = "".join(
        f'<tr><td class="name">{html.escape(k)}</td><td>{_f(v)}</td></tr>'
        for k, v in sorted(attrs.items())
        if np.ndim(v) == 0
    )
    return (
        (f"<details><summary>{html.escape(title)}</summary>\n<table>\n{rows}\n</table>\n</details>")
        if rows
        else ""
    )


def _lead_section(title: str, lead: str, figs: Any, details: list[str]) -> str:
    """A report section: its heading, the one-sentence lead, its figures, then the folded
    details."""
    return (
        f"<h2>{title}</h2>\n"
        f'<p class="lead">{lead}</p>\n' + _section_figures(list(figs)) + "\n" + "\n".join(details)
    )


def _section_figures(figs: list[str]) -> str:
    return f'<div class="figures">\n{chr(10).join(figs)}\n</div>' if figs else ""


def _tuning_table(tree: Mapping[str, Any] | None, figs: list[str] = ()) -> str:
    """The tuning section: per tuned controller one comparison table, paper (study) gains
    against tuned gains with the held-out metric [95% CI] of each, the paired improvement
    [95% CI] and the win rate (docs/results-format.md, ``/tuning``); the attributes folded."""
    from ductjax.metrics import METRIC_UNITS

    parts = []
    for c, g in _groups(tree).items():
        if "gain_names" not in g:
            continue
        a = g.get("attrs", {})
        names = list(g["gain_names"])
        metric = str(a.get("metric", "pos_rms"))
        unit = METRIC_UNITS.get(metric, "")
        gain = {
            k: np.asarray(g[k])
            for k in ("initial", "tuned")
            if k in g and np.size(g[k]) == len(names)
        }
        held = {
            "initial": (
                "heldout_J_initial",
                "heldout_J_initial_ci95_lo",
                "heldout_J_initial_ci95_hi",
            ),
            "tuned": ("heldout_J_tuned", "heldout_J_tuned_ci95_lo", "heldout_J_tuned_ci95_hi"),
        }
        has_held = all(k in a for ks in held.values() for k in ks)
        head = (
            '<tr><th class="name">gains</th>'
            + "".join(f"<th>{html.escape(str(n))}</th>" for n in names)
            + (
                f"<th>held-out mean {html.escape(metric)} [{html.escape(unit)}] [95% CI]</th>"
                if has_held
                else ""
            )
            + "</tr>"
        )
        rows = []
        for k, label in (("initial", "paper gains (the study's)"), ("tuned", "tuned gains")):
            if k not in gain:
                continue
            cells = "".join(f"<td>{_f(v)}</td>" for v in gain[k])
            if has_held:
                cells += f"<td>{_ci(*(a[x] for x in held[k]))}</td>"
            rows.append(f'<tr><td class="name">{label}</td>{cells}</tr>')
        imp = ("heldout_improvement", "heldout_improvement_ci95_lo", "heldout_improvement_ci95_hi")
        if all(k in a for k in imp) and "heldout_win_rate" in a:
            n_held = int(a.get("heldout_stop", 0)) - int(a.get("heldout_start", 0))
            rows.append(
                f'<tr class="key"><td class="name">improvement (paired, initial − tuned)</td>'
                f'<td class="name" colspan="{len(names)}">tuned better on '
                f"{100 * float(a['heldout_win_rate']):.0f} % of the {n_held} held-out samples "
                f"(win rate {_f(a['heldout_win_rate'])})</td>"
                + (f"<td>{_ci(*(a[x] for x in imp))}</td>" if has_held else "")
                + "</tr>"
            )
        note = ""
        if "heldout_start" in a and "train_stop" in a:
            note = (
                f'<p class="note">Trained on samples {int(a.get("train_start", 0))}..'
                f"{int(a['train_stop']) - 1}; held out (disjoint): {int(a['heldout_start'])}.."
                f"{int(a.get('heldout_stop', 0)) - 1}, the same samples for both gain sets.</p>"
            )
        parts.append(
            f"<h3>{_swatch(c)}</h3>\n<table>\n{head}\n"
            + "\n".join(rows)
            + "\n</table>\n"
            + note
            + _attr_details("All tuning attributes", a)
        )
    if not parts:
        return ""
    return "<h2>Robust gain tuning</h2>\n" + "\n".join(parts) + "\n" + _section_figures(list(figs))


def _folded_table(
    c: str,
    what: str,
    row_name: str,
    names: list[str],
    g: Mapping[str, Any],
    keys: tuple[str, ...],
    order: Any,
) -> str:
    """One controller's per-row arrays ``keys`` of group ``g`` (rows ``names`` in ``order``)
    and its attributes, in a collapsed ``<details>``."""
    cols = [k for k in keys if k in g and np.size(g[k]) == len(names)]
    rows = "".join(
        f'<tr><td class="name">{html.escape(str(names[j]))}</td>'
        + "".join(f"<td>{_f(np.asarray(g[k])[j])}</td>" for k in cols)
        + "</tr>"
        for j in order
    )
    return (
        f"<details><summary>{_swatch(c)}: {what} and attributes</summary>\n<table>\n"
        f'<tr><th class="name">{row_name}</th>'
        + "".join(f"<th>{k}</th>" for k in cols)
        + f"</tr>\n{rows}\n</table>\n"
        + _attr_details("attributes", g.get("attrs", {}))
        + "</details>"
    )


def _sensitivity_section(tree: Mapping[str, Any] | None, figs: list[str] = ()) -> str:
    """Headline (the most influential gain of each controller, by |elasticity|), the
    figures, then the elasticities and the attributes folded away."""
    from ductjax.plots import label_of

    lines, details = [], []
    metric = "pos_rms"
    for c, g in _groups(tree).items():
        if "gain_names" not in g or "elasticity" not in g:
            continue
        a = g.get("attrs", {})
        metric = str(a.get("metric", metric))
        names, e = list(g["gain_names"]), np.asarray(g["elasticity"], float)
        if not np.isfinite(e).any():
            continue
        i = int(np.nanargmax(np.abs(e)))
        lines.append(
            f"{names[i]} for {label_of(c)} (elasticity {e[i]:+.3g}: 1 % more "
            f"{names[i]} changes J by {e[i]:+.3g} %)"
        )
        details.append(
            _folded_table(
                c,
                "elasticities",
                "gain",
                names,
                g,
                ("elasticity", "grad", "fd_rel_err"),
                range(len(names)),
            )
        )
    if not lines:
        return ""
    head = (
        f"The most influential gain on the mean {html.escape(metric)} (J): "
        + html.escape("; ".join(lines))
        + "."
    )
    return _lead_section("Gain sensitivity", head, figs, details)


def _gsa_section(tree: Mapping[str, Any] | None, figs: list[str] = ()) -> str:
    """Headline (the most influential parameter of each controller, by the total Sobol
    index ST), the figure, then the indices and the attributes folded away."""
    from ductjax.plots import label_of

    lines, details = [], []
    metric = "pos_rms"
    for c, g in _groups(tree).items():
        if not all(k in g for k in ("names", "S1", "ST")):
            continue
        a = g.get("attrs", {})
        metric = str(a.get("metric", metric))
        names = [str(n) for n in g["names"]]
        st = np.asarray(g["ST"], float)
        if not len(st) or not np.isfinite(st).any():
            continue
        i = int(np.nanargmax(st))
        lines.append(
            f"{names[i]} for {label_of(c)} (ST {st[i]:.2g}: it explains "
            f"{100 * min(st[i], 1.0):.0f} % of the variance, with its interactions)"
        )
        details.append(
            _folded_table(
                c,
                "Sobol indices",
                "parameter",
                names,
                g,
                ("S1", "S1_conf", "ST", "ST_conf"),
                np.argsort(-st, kind="stable"),
            )
        )
    if not lines:
        return ""
    head = (
        f"The most influential parameter on {html.escape(metric)}: "
        + html.escape("; ".join(lines))
        + "."
    )
    return _lead_section("Global sensitivity", head, figs, details)


def _provenance(attrs: Mapping[str, Any]) -> str:
    keys = (
        "ductjax_version",
        "jax_version",
        "seed",
        "n_samples",
        "dtype",
        "created",
        "backend",
        "devices",
        "wall_time_s",
        "schema",
    )
    rows = []
    for k in keys:
        if k in attrs:
            v = attrs[k]
            v = f"{float(v):.1f} s" if k == "wall_time_s" else str(v)
            rows.append(f'<tr><th class="name">{k}</th><td class="name">{html.escape(v)}</td></tr>')
    return "<table>\n" + "\n".join(rows) + "\n</table>"


def _worst_case_table(results) -> str:
    """``/worst_case``: controller x (metric, value, mc_max, n_simulations, faces, the worst
    plant), then the cross-evaluation (docs/model.md §13)."""
    groups = {c: g for c, g in _groups(results.extra.get("worst_case")).items() if "attrs" in g}
    if not groups:
        return ""
    params = list(
        dict.fromkeys(p for g in groups.values() for p in g.get("params", {}).get("attrs", {}))
    )
    cols = ("metric", "value", "mc_max", "n_simulations", "faces")
    head = "".join(f"<th>{html.escape(k)}</th>" for k in cols + tuple(params))
    rows = []
    for c, g in groups.items():
        a, x = g["attrs"], g.get("params", {}).get("attrs", {})
        cells = "".join(f"<td>{_f(a.get(k, ''))}</td>" for k in cols)
        cells += "".join(f"<td>{_f(x.get(p, ''))}</td>" for p in params)
        rows.append(f'<tr><td class="name">{_swatch(c)}</td>{cells}</tr>')
    ctrls = list(groups)
    cross = [
        f'<tr><td class="name">{_swatch(c)}</td>'
        + "".join(
            f"<td>{_f(groups[c].get('cross', {}).get('attrs', {}).get(w, ''))}</td>" for w in ctrls
        )
        + "</tr>"
        for c in ctrls
    ]
    return (
        '<h2>Worst case</h2>\n<p class="note">The worst plant of each controller in the '
        "uncertainty box, found by projected gradient ascent: <i>value</i> is the metric "
        "there (forward engine, worst of the shared disturbance draws), <i>mc_max</i> the "
        "largest among the Monte Carlo samples, <i>faces</i> the box faces it sits on."
        '</p>\n<table id="worst_case">\n<tr><th class="name">controller</th>'
        f"{head}</tr>\n" + "\n".join(rows) + '\n</table>\n<p class="note">Each '
        "controller (row) at every controller's worst plant (column).</p>\n"
        '<table id="worst_case_cross">\n<tr><th class="name">controller \\ worst '
        "plant of</th>"
        + "".join(f"<th>{_swatch(w)}</th>" for w in ctrls)
        + "</tr>\n"
        + "\n".join(cross)
        + "\n</table>"
    )


def _alpha(a: Mapping[str, Any]) -> str:
    """The margin bracket of one /margin group's attrs."""
    if bool(a.get("meets_at_study_box")) or "alpha_hi" not in a:
        return "≥ 1: meets at the study box"
    return f"{_f(a['alpha_lo'])} … {_f(a['alpha_hi'])}"


def _margin_table(results) -> str:
    """``/margin``: controller x requirement -> alpha_lo … alpha_hi and value_hi, then the
    per-parameter margins where present (docs/model.md §13)."""
    groups = {
        c: {k: v for k, v in _groups(g).items() if "attrs" in v}
        for c, g in _groups(results.extra.get("margin")).items()
    }
    groups = {c: g for c, g in groups.items() if g}
    if not groups:
        return ""
    reqs = list(dict.fromkeys(k for g in groups.values() for k in g))
    limits = {k: next(g[k]["attrs"].get("limit") for g in groups.values() if k in g) for k in reqs}
    head = "".join(f"<th>{html.escape(f'{k} ≤ {_f(limits[k])}')}</th>" for k in reqs)
    rows, per = [], []
    for c, g in groups.items():
        cells = "".join(
            f"<td>{_alpha(g[k]['attrs'])}; value_hi {_f(g[k]['attrs'].get('value_hi', '–'))}</td>"
            if k in g
            else "<td></td>"
            for k in reqs
        )
        rows.append(f'<tr><td class="name">{_swatch(c)}</td>{cells}</tr>')
        for k in reqs:
            for p, m in _groups(g.get(k, {}).get("per_parameter")).items():
                a = m.get("attrs", {})
                per.append(
                    f'<tr><td class="name">{_swatch(c)}</td><td class="name">'
                    f'{html.escape(k)}</td><td class="name">{html.escape(p)}</td>'
                    f"<td>{_alpha(a)}</td><td>{_f(a.get('value_hi', '–'))}</td></tr>"
                )
    per_html = (
        ""
        if not per
        else '<p class="note">Only one parameter uncertain at a time.</p>\n'
        '<table id="margin_per_parameter">\n<tr><th class="name">controller</th>'
        '<th class="name">requirement</th><th class="name">parameter</th>'
        "<th>α</th><th>value_hi</th></tr>\n" + "\n".join(per) + "\n</table>"
    )
    return (
        '<h2>Robustness margins</h2>\n<p class="note">The largest scaling α of the '
        "uncertainty box about the nominal plant (α = 1: the study's box) at which the "
        "worst case still meets the requirement: it meets it at α_lo and breaks it at "
        'α_hi, where the worst plant\'s metric is value_hi.</p>\n<table id="margin">\n'
        f'<tr><th class="name">controller</th>{head}</tr>\n'
        + "\n".join(rows)
        + "\n</table>\n"
        + per_html
    )


def _figure_html(spec: FigureSpec, path: Path, fmt: str) -> str:
    cap = html.escape(spec.caption)
    cls = ' class="wide"' if spec.wide else ""
    if fmt in _MIME:
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        body = f'<img src="data:{_MIME[fmt]};base64,{data}" alt="{cap}">'
    else:  # pdf: browsers cannot show it inline everywhere, so link the file next to the page
        body = f'<p><a href="{html.escape(path.name)}">{html.escape(path.name)}</a></p>'
    return (
        f'<figure id="{spec.name}"{cls}>\n{body}\n<figcaption><b>{spec.name}.</b> {cap}'
        "</figcaption>\n</figure>"
    )


#: what each analysis group of a results file holds, in the words of the report's first line
_HOLDS = {
    "worst_case": "the worst-case search (/worst_case)",
    "margin": "the robustness margins (/margin)",
    "sensitivity": "the gain sensitivities (/sensitivity)",
    "tuning": "the robust gain tuning (/tuning)",
    "gsa": "the Sobol indices (/gsa)",
    "rare": "the subset simulation (/rare)",
}


def _compared(results) -> str:
    from ductjax.plots import label_of

    cfg = results.config
    ctrls = ", ".join(label_of(c) for c in results.controllers) or "no controllers"
    # n_samples is the study's, also in a file that an analysis command made without `run`
    # (its /samples drawn, none simulated): the samples are those with metrics
    n = int(results.attrs.get("n_samples", 0)) if results.metrics else 0
    held = [words for g, words in _HOLDS.items() if g in results.extra]
    if n:
        what = (
            f"{n} Monte Carlo samples of the uncertain plant "
            f"({', '.join(u.name for u in cfg.uncertainty)}) on common random numbers"
        )
    elif not held:
        what = "the nominal run only (no Monte Carlo samples)"
    else:
        runs = ["the nominal run"] if results.nominal else []
        what = f"no Monte Carlo samples; the file holds {_and(runs + held)}"
    return html.escape(
        f"{ctrls} tracking the {cfg.reference_kind} path for {cfg.time.horizon:g} s: {what}."
    )


def _and(items: list[str]) -> str:
    """'a', 'a and b', 'a, b and c'."""
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def _headline(results) -> str:
    from ductjax.plots import label_of

    if results.paired:
        compared = {c: results.paired[c] for c in results.controllers[1:] if c in results.paired}
        return headline(results.summary, compared, baseline=results.controllers[0])
    if results.summary:  # a Monte Carlo study of one controller: nothing to compare
        parts = [
            f"{label_of(c)}: mean pos_rms {_qty(ms['pos_rms']['mean'], 'm')} "
            f"(95% CI [{_qty(ms['pos_rms']['ci95_lo'], 'm')}, "
            f"{_qty(ms['pos_rms']['ci95_hi'], 'm')}]), p95 {_qty(ms['pos_rms']['p95'], 'm')}"
            for c, ms in results.summary.items()
            if "pos_rms" in ms
        ]
        return "No paired comparison in this file. " + "; ".join(parts) + "."
    nom = {c: r["metrics"].get("pos_rms") for c, r in results.nominal.items()}
    if nom and None not in nom.values():
        vals = ", ".join(f"{_qty(v, 'm')} for {label_of(c)}" for c, v in nom.items())
        return f"Nominal run only: pos_rms is {vals}. Run a Monte Carlo study for robustness."
    return "This file holds no comparison."


def _resolved_config(results) -> str:
    """The stored config text, with its [requirements] table replaced by the limits of the
    file's /requirements when they differ: ``ductjax verify`` with other limits rewrites the
    verdicts but not the run's config, and the page must show what its verdicts judged."""
    import re

    from ductjax.config import RequirementsSection

    text = str(results.attrs.get("config", ""))
    _, limits = _stored_limits(results.requirements)
    if not limits:
        return text
    a = results.requirements.get("attrs", {})
    stored = RequirementsSection(
        limits=limits,
        confidence=float(a.get("confidence", results.config.requirements.confidence)),
        target_p_fail=float(a.get("target_p_fail", results.config.requirements.target_p_fail)),
    )
    if stored == results.config.requirements:
        return text
    table = r"^\[requirements\]\n(?:[^\[\n].*\n|\n)*"  # to the next table's header
    new = re.search(table, dataclasses.replace(results.config, requirements=stored).to_toml(), re.M)
    note = (
        "# the limits of /requirements, which the verdicts above were computed with "
        "(ductjax verify), not the run's\n"
    )
    block = note + new.group(0).rstrip("\n") + "\n\n"
    if re.search(table, text, re.M):
        return re.sub(table, lambda _: block, text, count=1, flags=re.M)
    at = re.search(r"^\[rare\]\n", text, re.M)  # the table after [requirements]
    return (
        text[: at.start()] + block + text[at.start() :]
        if at
        else text.rstrip("\n") + "\n\n" + block
    )


#: figures drawn in their own section (headline, figure, details) rather than in the grid
_SECTION_FIGURES = ("tuning_", "sensitivity_", "gsa_")


def _sections(results, figures: list[tuple[FigureSpec, Path]], fmt: str) -> str:
    """The tuning, sensitivity and gsa sections, each with its own figures."""

    def figs(prefix: str) -> list[str]:
        return [_figure_html(s, p, fmt) for s, p in figures if s.name.startswith(prefix)]

    parts = [
        _tuning_table(results.extra.get("tuning"), figs("tuning_")),
        _sensitivity_section(results.extra.get("sensitivity"), figs("sensitivity_")),
        _gsa_section(results.extra.get("gsa"), figs("gsa_")),
    ]
    return "\n".join(p for p in parts if p)


def render_html(results, figures: list[tuple[FigureSpec, Path]], fmt: str) -> str:
    """The report page, from the results and the figure files already written."""
    from importlib.resources import files

    template = Template(files("ductjax").joinpath("templates/report.html").read_text("utf-8"))
    return template.substitute(
        name=html.escape(results.config.name),
        compared=_compared(results),
        headline=html.escape(_headline(results)),
        verdicts=_verdict_table(results),
        robust=_worst_case_table(results) + _margin_table(results),
        summary=_summary_table(results),
        paired=_paired_table(results),
        nominal=_nominal_table(results),
        extra_tables=_sections(results, figures, fmt),
        figures="\n".join(
            _figure_html(s, p, fmt) for s, p in figures if not s.name.startswith(_SECTION_FIGURES)
        )
        or '<p class="note">No figures: the file holds no runs.</p>',
        config=html.escape(_resolved_config(results)),
        provenance=_provenance(results.attrs),
        source=f"<code>{html.escape(results.path.name)}</code>",
    )


def write_figures_and_page(
    results, out_dir: str | os.PathLike, fmt: str = "png", processes: int | None = None
) -> tuple[Path, list[Path]]:
    """Draw every figure of ``results`` (a :class:`~ductjax.store.Results` or a file path)
    into ``out_dir`` as ``fmt`` and write ``report.html`` there; returns (page, figures).

    ``processes``: how many processes draw the figures (see :func:`draw_in_processes`);
    None: one per core this process may run on."""
    from ductjax.store import open_results, remove_stale_temporaries, replacing

    if fmt not in FORMATS:
        raise StudyError(f"--format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if isinstance(results, (str, os.PathLike)):
        results = open_results(results)
    from ductjax.plots import use_controllers

    use_controllers(results.controllers, results.labels)  # colours by position in the study
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        specs = report_figures(results)
        written = list(zip(specs, _save_figures(specs, out_dir, fmt, processes)))
        page = out_dir / "report.html"
        remove_stale_temporaries(page)  # of reports killed before they were renamed
        with replacing(page) as tmp:
            tmp.write_text(render_html(results, written, fmt), encoding="utf-8")
    except OSError as exc:
        raise StudyError(f"{out_dir}: cannot write the report: {exc.strerror or exc}") from exc
    return page, [p for _, p in written]


def _save_figures(
    specs: list[FigureSpec], out_dir: Path, fmt: str, processes: int | None = None
) -> list[Path]:
    """Draw each figure into ``out_dir/<name>.<fmt>`` (:func:`draw_in_processes`); their paths."""
    from ductjax.plots import save_figure

    paths = [out_dir / f"{s.name}.{fmt}" for s in specs]
    draw_in_processes(lambda i: save_figure(specs[i].draw(), paths[i]), len(specs), processes)
    return paths


def _die_with(parent: int) -> None:
    """Have the kernel kill this (forked) process when ``parent`` ends, however it ends: a
    command that leaves at once on Ctrl-C (commands/_interrupt.py) kills no child itself.
    Linux's ``PR_SET_PDEATHSIG``; a parent already gone ends the child now."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - no prctl: the parent kills us
        return
    if os.getppid() != parent:
        os._exit(1)


def draw_in_processes(draw: Callable[[int], Any], n: int, processes: int | None = None) -> None:
    """Call ``draw(i)`` once for each i in 0 .. n-1, over up to ``processes`` processes.

    Drawing is single-threaded Python (matplotlib's layout and Agg rendering take most of a
    report's time), so on Linux with several cores the figures are shared with forked
    copies of this process. The figure numbers wait in a pipe, each process reads the next
    one (a 4-byte read from a pipe is atomic, so no lock is held that a dying child could
    keep), and each child says through a pipe of its own which figures it finished. The
    children inherit the figures' data (nothing is pickled), touch neither JAX nor the
    results file, run with SIGINT and SIGTERM blocked (an interrupt is this process's to
    handle: it then kills them) and leave with ``os._exit``. Whatever a child did not
    report finished (it failed or was killed) is drawn here, afterwards, so an error
    surfaces as it would without the children and no figure is ever missing. With
    ``processes`` 1, on another platform or without ``os.fork``, everything is drawn here,
    in order.

    Args:
        draw: draws figure i and writes its file.
        n: the number of figures (at most 16384, what the pipe holds).
        processes: at most this many processes in all, this one included; None: one per
            core this process may run on.

    Raises:
        ValueError: ``processes`` is not a positive int.
    """
    import sys
    import warnings

    if processes is not None and (
        not isinstance(processes, int) or isinstance(processes, bool) or processes < 1
    ):
        raise ValueError(f"processes: must be a positive int or None, got {processes!r}")
    from ductjax.jaxsetup import usable_cores

    want = usable_cores() if processes is None else processes
    workers = min(want, n) - 1
    if workers < 1 or sys.platform != "linux" or not hasattr(os, "fork") or n > 16384:
        for i in range(n):
            draw(i)
        return
    import contextlib
    import signal
    import struct

    queue, fill = os.pipe()
    os.write(fill, struct.pack(f"{n}i", *range(n)))
    os.close(fill)  # before any fork: a read past the last figure then returns b""

    def take() -> int | None:
        data = os.read(queue, 4)
        return struct.unpack("i", data)[0] if data else None

    quiet = {signal.SIGINT, signal.SIGTERM}
    sys.stdout.flush()
    sys.stderr.flush()
    children: list[tuple[int, int]] = []  # (pid, read end of its pipe)
    mine: set[int] = set()
    done: set[int] = set()
    parent = os.getpid()
    try:
        for _ in range(workers):
            r, w = os.pipe()
            pid = -1
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, quiet)
            try:
                with warnings.catch_warnings():
                    # JAX warns at every fork of a process that started its backend; the
                    # child never calls JAX.
                    warnings.simplefilter("ignore", RuntimeWarning)
                    warnings.simplefilter("ignore", DeprecationWarning)
                    pid = os.fork()
                if pid == 0:  # the child: draw, report each finished figure, never return
                    status = 0
                    try:
                        _die_with(parent)
                        os.close(r)
                        while (i := take()) is not None:
                            draw(i)
                            os.write(w, struct.pack("i", i))
                    except BaseException:  # the parent draws what is left, and raises there
                        status = 1
                    os._exit(status)
            finally:  # in this process only (the child left with os._exit), and also when
                # an interrupt lands between the fork and here: the child is recorded
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
                os.close(w)
                if pid > 0:
                    children.append((pid, r))
                else:  # the fork failed
                    os.close(r)
        while (i := take()) is not None:
            draw(i)
            mine.add(i)
    except BaseException:
        for pid, _ in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        raise
    finally:
        os.close(queue)
        interrupted = None
        for pid, r in children:  # every child is waited for, even if interrupted meanwhile
            with os.fdopen(r, "rb") as fh:
                data = b""
                while True:
                    try:
                        data += fh.read()
                        os.waitpid(pid, 0)
                        break
                    except KeyboardInterrupt as exc:
                        interrupted = exc
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(pid, signal.SIGKILL)
            done.update(struct.unpack(f"{len(data) // 4}i", data[: len(data) // 4 * 4]))
        if interrupted is not None:
            raise interrupted
    for i in sorted(set(range(n)) - done - mine):  # a child's that it did not finish
        draw(i)


def report_is_current(path: str | os.PathLike, out_dir: str | os.PathLike | None = None) -> bool:
    """Whether ``report.html`` in ``out_dir`` (default: the folder of the results file
    ``path``) was written after the results file last changed, i.e. is finished and up to
    date; a report interrupted before its page was renamed into place is not."""
    path = Path(path)
    page = (path.parent if out_dir is None else Path(out_dir)) / "report.html"
    try:
        return page.stat().st_mtime_ns >= path.stat().st_mtime_ns
    except FileNotFoundError:
        return False


def write_report(
    results, out_dir: str | os.PathLike, fmt: str = "png", processes: int | None = None
) -> Path:
    """Write every figure the results support and ``report.html`` into ``out_dir``.

    Args:
        results: a :class:`ductjax.store.Results` or the path of a results file.
        out_dir: where the figures and the page go (created if needed).
        fmt: the figure format, one of ``png``, ``pdf``, ``svg``. PNG and SVG are embedded in
            the page; PDF files are linked from it.
        processes: how many processes draw the figures; None: one per usable core.

    Returns:
        The path of ``report.html``.

    Raises:
        StudyError: a bad format, an unreadable results file (:class:`ResultsError`) or an
            output directory that cannot be written.
    """
    return write_figures_and_page(results, out_dir, fmt, processes)[0]
