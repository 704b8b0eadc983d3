"""Figures. Each plot function takes data (never computes it), an optional ``ax`` and returns
the figure. The palette is Okabe-Ito (colour-blind safe), and a controller's colour follows
its name, so that it is the same in every figure of every study: the built-in controllers
have fixed colours (:data:`CONTROLLER_COLORS`), any other name takes the free colour its
name hashes to. Call :func:`use_controllers` with the study's controllers before drawing
(their labels, and two other names of one study never share a colour). Legends sit outside
the axes, where they cover no data."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "OKABE_ITO",
    "CONTROLLER_COLORS",
    "plot_param_importance",
    "plot_rare_p_fail_curve",
    "REFERENCE_COLOR",
    "use_controllers",
    "use_study",
    "color_of",
    "label_of",
    "plot_trajectory",
    "plot_velocity_error",
    "plot_posture_angle",
    "plot_motor_torque",
    "plot_position_error",
    "nominal_figures",
    "save_figure",
    "plot_metric_ecdfs",
    "plot_paired_differences",
    "plot_error_band",
    "plot_metric_vs_parameters",
    "plot_elasticity_tornado",
    "plot_tuning_history",
    "plot_sobol_indices",
    "plot_p_fail_vs_limit",
    "plot_worst_case_runs",
    "plot_rho_distributions",
    "plot_worst_violations",
    "VIOLATION_COLOR",
]

# Okabe & Ito (2008), without black (the reference).
OKABE_ITO = ("#E69F00", "#0072B2", "#009E73", "#CC79A7", "#D55E00", "#56B4E9", "#F0E442")
REFERENCE_COLOR = "#000000"
#: the built-in controllers' colours, whatever study they are in (docs/analysis.md's plots
#: use the same): backstepping orange, backstepping + I-PD blue
CONTROLLER_COLORS = {"backstepping": OKABE_ITO[0], "backstepping_ipd": OKABE_ITO[1]}

Signals = Mapping[str, np.ndarray]

# name -> colour and label of the controllers being drawn (set by use_controllers); a name
# not there takes its own colour when first drawn.
_COLOR: dict[str, str] = {}
_LABEL: dict[str, str] = {}


def _own_color(name: str, taken: set[str]) -> str:
    """A controller's colour: its fixed one, else the colour its name hashes to (crc32, the
    same in every process), else the next one not ``taken``."""
    import zlib

    if name in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[name]
    free = [c for c in OKABE_ITO if c not in CONTROLLER_COLORS.values()]
    start = zlib.crc32(name.encode("utf-8")) % len(free)
    ring = free[start:] + free[:start]
    return next((c for c in ring if c not in taken), ring[0])


def use_controllers(names: Sequence[str], labels: Mapping[str, str] | None = None) -> None:
    """Colour and label the controllers ``names`` (a study's) from now on: each by its name
    (:func:`color_of`), two of them never alike while the palette lasts."""
    from ductjax.model.controllers import CONTROLLERS

    _COLOR.clear()
    fixed = [c for c in names if c in CONTROLLER_COLORS]  # the built-ins keep theirs first
    for c in fixed + [c for c in names if c not in CONTROLLER_COLORS]:
        _COLOR[c] = _own_color(c, set(_COLOR.values()))
    _LABEL.clear()
    _LABEL.update({c: CONTROLLERS[c].label for c in names if c in CONTROLLERS})
    _LABEL.update(labels or {})


def use_study(config: Any) -> None:
    """:func:`use_controllers` with a study config's controllers and labels."""
    ctrls = config.controllers()
    use_controllers([c.name for c in ctrls], {c.name: c.label for c in ctrls})


def color_of(controller: str) -> str:
    """The colour of ``controller``, by its name: fixed for a built-in, the same in every
    figure and study for any other (see :func:`use_controllers`)."""
    if controller not in _COLOR:
        _COLOR[controller] = _own_color(controller, set(_COLOR.values()))
    return _COLOR[controller]


def label_of(controller: str) -> str:
    if controller not in _LABEL:
        from ductjax.model.controllers import CONTROLLERS

        return CONTROLLERS[controller].label if controller in CONTROLLERS else controller
    return _LABEL[controller]


use_controllers(("backstepping", "backstepping_ipd"))  # the default study's order


def _fig_ax(ax: Any = None, figsize=(7.0, 4.0)):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
        return fig, ax
    return ax.figure, ax


#: where a one-panel figure's legend goes: right of the axes, outside the data (constrained
#: layout makes room for it)
OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.02, 1.0), "borderaxespad": 0.0}


def _label(ax: Any, xlabel: str, ylabel: str, title: str, grid: str = "both", **legend) -> None:
    """Axis labels (with units), title, legend (outside the axes) and a light grid: every
    panel has them."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(**(OUTSIDE | legend))
    ax.grid(axis=grid, alpha=0.3)


def _figure_legend(fig: Any, axes: Sequence[Any], **kw: Any) -> None:
    """One legend for a figure of several panels, right of them all (outside the data): each
    label once, in the order the panels first show it."""
    entries: dict[str, Any] = {}
    for a in axes:
        for h, lab in zip(*a.get_legend_handles_labels()):
            if not lab.startswith("_"):
                entries.setdefault(lab, h)
        if a.get_legend() is not None:
            a.get_legend().remove()
    if entries:
        # centred on the right: clear of a suptitle, which spans the legend's column too
        fig.legend(list(entries.values()), list(entries), **({"loc": "outside right center"} | kw))


def plot_trajectory(runs: Mapping[str, Signals], ax: Any = None):
    """Fig. 6a: the reference path and each controller's path in the plane [m]."""
    fig, ax = _fig_ax(ax)
    first = next(iter(runs.values()))
    ax.plot(first["Xr"], first["Yr"], "--", color=REFERENCE_COLOR, lw=1.2, label="reference")
    for c, s in runs.items():
        ax.plot(s["X"], s["Y"], color=color_of(c), lw=1.4, label=label_of(c))
    _label(ax, "X [m]", "Y [m]", "Trajectory")
    return fig


def _two_panels(runs, signals, ylabels, title, lw, axes):
    """Two signals of every run over time, one above the other."""
    if axes is None:
        fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True, constrained_layout=True)
    fig = axes[0].figure
    for c, s in runs.items():
        for a, name in zip(axes, signals):
            a.plot(s["t"], s[name], color=color_of(c), lw=lw, label=label_of(c))
    for a, ylabel in zip(axes, ylabels):
        a.set_ylabel(ylabel)
        a.grid(alpha=0.3)
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(title)
    _figure_legend(fig, axes)
    return fig


def plot_velocity_error(runs: Mapping[str, Signals], axes: Any = None):
    """Fig. 6b: velocity errors v_c1 - v [m/s] and v_c2 - omega [rad/s] over time."""
    return _two_panels(
        runs, ("ev", "eomega"), ("v_c1 − v [m/s]", "v_c2 − ω [rad/s]"), "Velocity error", 1.0, axes
    )


def plot_posture_angle(runs: Mapping[str, Signals], ax: Any = None):
    """Fig. 6c: heading phi and reference heading phi_r over time [rad]."""
    fig, ax = _fig_ax(ax)
    first = next(iter(runs.values()))
    ax.plot(first["t"], first["phir"], "--", color=REFERENCE_COLOR, lw=1.2, label="reference φ_r")
    for c, s in runs.items():
        ax.plot(s["t"], s["phi"], color=color_of(c), lw=1.2, label=label_of(c))
    _label(ax, "t [s]", "φ [rad]", "Posture angle")
    return fig


def plot_motor_torque(runs: Mapping[str, Signals], axes: Any = None):
    """Fig. 6d: right and left motor torques over time [N m]."""
    return _two_panels(
        runs, ("tau_R", "tau_L"), ("τ_R [N m]", "τ_L [N m]"), "Motor torque", 0.8, axes
    )


def plot_position_error(runs: Mapping[str, Signals], ax: Any = None):
    """Fig. 7: position error e_pos = sqrt(e_x^2 + e_y^2) over time [m], all controllers."""
    fig, ax = _fig_ax(ax)
    for c, s in runs.items():
        ax.plot(s["t"], np.hypot(s["ex"], s["ey"]), color=color_of(c), lw=1.2, label=label_of(c))
    _label(ax, "t [s]", "e_pos [m]", "Position error")
    return fig


NOMINAL_FIGURES = {
    "fig6a_trajectory": plot_trajectory,
    "fig6b_velocity_error": plot_velocity_error,
    "fig6c_posture_angle": plot_posture_angle,
    "fig6d_motor_torque": plot_motor_torque,
    "fig7_position_error": plot_position_error,
}


def save_figure(fig: Any, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def nominal_figures(
    runs: Mapping[str, Signals], out_dir: str | os.PathLike, fmt: str = "png"
) -> list[Path]:
    """Write Figs. 6a-d and 7 from the nominal signals {controller: signals}."""
    out_dir = Path(out_dir)
    return [
        save_figure(fn(runs), out_dir / f"{name}.{fmt}") for name, fn in NOMINAL_FIGURES.items()
    ]


# ----------------------------------------------------------------------------------------
# Monte Carlo figures. The statistics (medians, CIs, percentile bands, means of |gradient|)
# come in as data; the functions only sort values for the ECDF and draw.


def _unit(u: str) -> str:
    return f" [{u}]" if u else ""


def _row_axes(n: int, axes: Any = None, width: float = 4.2, height: float = 3.6):
    if axes is None:
        _, axes = plt.subplots(
            1, n, figsize=(width * n, height), constrained_layout=True, squeeze=False
        )
        axes = axes[0]
    return axes[0].figure, list(axes)


def _grid_axes(n: int, ncols: int = 4, width: float = 3.4, height: float = 3.0):
    nrows = -(-n // ncols)
    ncols = min(n, ncols)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(width * ncols, height * nrows),
        constrained_layout=True,
        squeeze=False,
    )
    flat = list(axes.ravel())
    for a in flat[n:]:
        a.set_visible(False)
    return fig, flat[:n]


def plot_metric_ecdfs(
    values: Mapping[str, Mapping[str, np.ndarray]],
    medians: Mapping[str, Mapping[str, float]],
    units: Mapping[str, str],
    *,
    axes: Any = None,
):
    """Overlaid ECDFs of each metric, one panel per metric, the medians marked.

    Args:
        values: controller -> metric -> [n_ok] values of the samples that finished ok.
        medians: controller -> metric -> median (the p50 of /summary).
        units: metric -> unit.
    """
    names = list(next(iter(values.values())))
    fig, axes = _row_axes(len(names), axes)
    for ax, m in zip(axes, names):
        for c, ms in values.items():
            x = np.sort(np.asarray(ms[m], float))
            y = np.arange(1, len(x) + 1) / max(len(x), 1)
            ax.step(x, y, where="post", color=color_of(c), lw=1.4, label=label_of(c))
            med = medians.get(c, {}).get(m)
            if med is not None:
                ax.axvline(med, color=color_of(c), ls=":", lw=1.2)
                ax.plot([med], [0.5], "o", color=color_of(c), ms=5)
        ax.set_xlabel(f"{m}{_unit(units.get(m, ''))}")
        ax.set_ylabel("share of samples ≤ x")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{m} (dotted: median)")
        ax.grid(alpha=0.3)
    _figure_legend(fig, axes, fontsize="small")
    return fig


def plot_paired_differences(
    diffs: Mapping[str, np.ndarray],
    stats: Mapping[str, Mapping[str, float]],
    units: Mapping[str, str],
    *,
    names: tuple[str, str] = ("backstepping", "backstepping_ipd"),
    axes: Any = None,
):
    """Histograms of the per-sample difference a − b of each metric, with its mean, 95% CI
    and the win rate of b (the share of samples where b is lower).

    Args:
        diffs: metric -> [n_ok] per-sample differences (both controllers ok).
        stats: metric -> {mean, ci95_lo, ci95_hi, win_rate} (/summary/paired).
        units: metric -> unit.
        names: the controllers (a, b) of the difference.
    """
    a, b = names
    fig, axes = _row_axes(len(diffs), axes)
    for ax, (m, d) in zip(axes, diffs.items()):
        d = np.asarray(d, float)
        s = stats[m]
        # Neutral colours: a difference belongs to neither controller.
        ax.hist(d, bins=max(5, min(40, len(d) // 4)), color="#BBBBBB", label="per sample")
        ax.plot(d, np.zeros_like(d), "|", color="#444444", ms=8)
        ax.axvline(0.0, color=REFERENCE_COLOR, ls="--", lw=1.0, label="no difference")
        ax.axvspan(
            s["ci95_lo"], s["ci95_hi"], color=REFERENCE_COLOR, alpha=0.18, label="95% CI of mean"
        )
        ax.axvline(s["mean"], color=REFERENCE_COLOR, lw=2.0, label="mean")
        ax.set_xlabel(f"Δ{m}{_unit(units.get(m, ''))}")
        ax.set_ylabel("samples")
        ax.set_title(f"{m}: mean {s['mean']:.3g}, win rate {100 * s['win_rate']:.0f}%")
        ax.grid(alpha=0.3)
    _figure_legend(fig, axes, fontsize="small")
    fig.suptitle(
        f"Paired difference per sample: {label_of(a)} − {label_of(b)} "
        f"(win rate: share of samples where {label_of(b)} is lower)"
    )
    return fig


#: hatches that tell overlapping bands apart, one per controller in drawing order
HATCHES = ("//", "\\\\", "..", "xx", "++", "--", "oo")


def plot_error_band(
    t: np.ndarray,
    bands: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    ax: Any = None,
    *,
    unit: str = "m",
):
    """e_pos over time: the median and the p5-p95 band across samples, per controller. Each
    band is lightly filled, hatched (a hatch per controller) and edged by thin lines in its
    controller's colour, so that where two bands overlap both stay readable.

    Args:
        t: [K] times [s].
        bands: controller -> (p05, p50, p95), each [K] in ``unit``.
    """
    fig, ax = _fig_ax(ax)
    for i, (c, (lo, med, hi)) in enumerate(bands.items()):
        col = color_of(c)
        ax.fill_between(t, lo, hi, facecolor=col, alpha=0.12, lw=0)
        ax.fill_between(
            t,
            lo,
            hi,
            facecolor="none",
            edgecolor=col,
            hatch=HATCHES[i % len(HATCHES)],
            lw=0,
            label=f"{label_of(c)} p5–p95",
        )
        for edge in (lo, hi):
            ax.plot(t, edge, color=col, lw=0.7, ls="--")
        ax.plot(t, med, color=col, lw=1.8, label=f"{label_of(c)} median")
    # The bands fill the axes from end to end: the legend goes outside, right of the data.
    _label(
        ax,
        "t [s]",
        f"e_pos{_unit(unit)}",
        "Position error across Monte Carlo samples",
        fontsize="small",
    )
    return fig


def plot_metric_vs_parameters(
    samples: Mapping[str, np.ndarray],
    values: Mapping[str, np.ndarray],
    metric: str,
    *,
    metric_unit: str,
    param_units: Mapping[str, str],
):
    """A metric against each uncertain parameter, one scatter panel per parameter.

    Args:
        samples: parameter -> [n] drawn values.
        values: controller -> [n] metric values (NaN where a sample did not finish ok).
    """
    fig, axes = _grid_axes(len(samples))
    for ax, (p, x) in zip(axes, samples.items()):
        for c, y in values.items():
            # rasterized: one image, not one vector path per point, in a PDF or SVG
            ax.scatter(
                x, y, s=9, alpha=0.6, color=color_of(c), label=label_of(c), lw=0, rasterized=True
            )
        ax.set_xlabel(f"{p}{_unit(param_units.get(p, ''))}")
        ax.set_ylabel(f"{metric}{_unit(metric_unit)}")
        ax.grid(alpha=0.3)
    _figure_legend(fig, axes, fontsize="small")
    fig.suptitle(f"{metric} against each uncertain parameter")
    return fig


def plot_p_fail_vs_limit(
    curves: Mapping[str, Mapping[str, Any]],
    units: Mapping[str, str],
    confidence: float = 0.95,
    *,
    target_p_fail: float | None = None,
    axes: Any = None,
):
    """p_fail against the limit: per requirement metric, the empirical P(metric > x) of each
    controller with its exact Clopper–Pearson band, a vertical line at the study's limit and
    a horizontal one at target_p_fail (log scale, so small probabilities stay visible).

    Args:
        curves: metric -> {"limit": float, controller: {"x", "p", "lo", "hi": [P]}}
            (``ductjax.engine.verdicts.exceedance_curves``).
        units: metric -> unit.
    """
    names = list(curves)
    fig, axes = _row_axes(len(names), axes)
    for ax, m in zip(axes, names):
        limit = curves[m]["limit"]
        runs = {c: d for c, d in curves[m].items() if c != "limit"}
        # Bottom of the log axis: below the smallest upper bound (p = 0 has none) and the
        # target, so both show; a lower bound of 0 is drawn at that bottom.
        floor = min([float(np.min(d["hi"])) for d in runs.values()] + [target_p_fail or 1.0])
        bottom = max(floor / 3.0, 1e-6)
        for c, d in runs.items():
            x = np.asarray(d["x"], float)
            ax.fill_between(
                x,
                np.maximum(d["lo"], bottom),
                d["hi"],
                step="post",
                color=color_of(c),
                alpha=0.2,
                lw=0,
            )
            ax.step(x, d["p"], where="post", color=color_of(c), lw=1.4, label=label_of(c))
        ax.axvline(limit, color=REFERENCE_COLOR, ls="--", lw=1.0, label="the study's limit")
        if target_p_fail is not None:
            ax.axhline(
                target_p_fail,
                color=REFERENCE_COLOR,
                ls=":",
                lw=1.0,
                label=f"target p_fail {target_p_fail:g}",
            )
        ax.set_yscale("log", nonpositive="mask")
        ax.set_ylim(bottom, 1.5)
        ax.set_xlabel(f"limit x on {m}{_unit(units.get(m, ''))}")
        ax.set_ylabel("P(fail) = P(metric > x)")
        ax.set_title(f"{m}: limit {limit:g}{_unit(units.get(m, ''))}")
        ax.grid(alpha=0.3, which="both")
    _figure_legend(fig, axes, fontsize="small")
    fig.suptitle(
        f"p_fail against the limit (shaded: exact {100 * confidence:g}% Clopper–Pearson band)"
    )
    return fig


def plot_rare_p_fail_curve(
    curves: Mapping[str, Mapping[str, Any]],
    xlabel: str,
    limit: float,
    *,
    confidence: float = 0.95,
    floor: float = 1e-5,
    ax: Any = None,
):
    """P(fail) against the requirement limit, down to ``floor``, one curve per controller:
    the subset-simulation CCDF (solid), its p_fail at the study's limit with the interval
    (marker and bar), and plain Monte Carlo's P(fail) with its exact band where present
    (dashed, shaded), on a log axis from 1e-1 to ``floor``.

    Args:
        curves: controller -> {"x": [P] limit values, "p": [P] subset-simulation P(fail),
            "p_fail", "lo", "hi": at ``limit``; optional "mc_x", "mc_p", "mc_lo", "mc_hi"}.
        xlabel: what x is (the requirement limit, or the factor on every limit).
        limit: the study's limit on the x axis.
    """
    fig, ax = _fig_ax(ax, figsize=(7.0, 4.6))
    shown = []  # the x where some curve is on the axis, to fit the x range to them
    for c, d in curves.items():
        col = color_of(c)
        p = np.where(np.asarray(d["p"], float) > 0, d["p"], np.nan)  # log axis: no zeros
        x = np.asarray(d["x"], float)
        shown.append(x[(p >= floor / 3) & (p <= 0.15)])
        if "mc_x" in d:
            ax.fill_between(
                d["mc_x"],
                np.maximum(d["mc_lo"], floor / 3),
                d["mc_hi"],
                step="post",
                color=col,
                alpha=0.15,
                lw=0,
            )
            ax.step(
                d["mc_x"],
                d["mc_p"],
                where="post",
                color=col,
                ls="--",
                lw=1.0,
                label=f"{label_of(c)}: plain Monte Carlo",
            )
        ax.plot(x, p, color=col, lw=1.8, label=f"{label_of(c)}: subset simulation")
        if not d.get("converged", True):  # unresolved: only the bound P(fail) <= hi
            ax.plot(
                [limit],
                [d["hi"]],
                marker="v",
                ms=8,
                color=col,
                ls="none",
                label=f"{label_of(c)}: P(fail) ≤ {d['hi']:.2g} at the limit",
            )
        elif d["p_fail"] > 0:
            ax.errorbar(
                [limit],
                [d["p_fail"]],
                yerr=[[d["p_fail"] - d["lo"]], [d["hi"] - d["p_fail"]]],
                fmt="o",
                color=col,
                capsize=4,
                ms=5,
            )
    ax.axvline(limit, color=REFERENCE_COLOR, ls=":", lw=1.0, label=f"study limit {limit:g}")
    ax.set_yscale("log")
    ax.set_ylim(floor / 3, 1e-1 * 1.5)
    xs = np.concatenate(shown + [np.array([limit])])
    pad = 0.05 * (xs.max() - xs.min() or abs(limit) or 1.0)
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("P(fail)")
    ax.set_title(
        f"P(fail) against the limit (bars: {100 * confidence:g}% interval at the study's limit)"
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small", **OUTSIDE)
    return fig


def plot_elasticity_tornado(
    gain_names: Any, elasticity: np.ndarray, controller: str, *, metric: str, ax: Any = None
):
    """Elasticities g·∂J/∂g / J of one controller, sorted by magnitude (largest on top)."""
    fig, ax = _fig_ax(ax, figsize=(6.0, 0.45 * len(gain_names) + 1.5))
    e = np.asarray(elasticity, float)
    order = np.argsort(np.abs(e))
    ax.barh(np.arange(len(e)), e[order], color=color_of(controller), label=label_of(controller))
    ax.set_yticks(np.arange(len(e)), [str(gain_names[i]) for i in order])
    ax.axvline(0.0, color=REFERENCE_COLOR, lw=0.8)
    _label(
        ax,
        f"elasticity g·∂J/∂g / J [1]  (J = mean {metric})",
        "gain",
        f"Gain elasticities: {label_of(controller)}",
        grid="x",
        loc="lower right",
    )
    return fig


def plot_param_importance(
    index: Mapping[str, Mapping[str, float]], metric: str = "pos_rms", ax: Any = None
):
    """The spread-scaled index of each uncertain parameter, mean |∂metric/∂p| × sd(p) / J
    (dimensionless: the relative change of the mean metric J per standard deviation of p),
    grouped horizontal bars, one colour per controller, the largest on top.

    Args:
        index: controller -> parameter -> index [1].
    """
    params = sorted(
        {p for v in index.values() for p in v},
        key=lambda p: max(v.get(p, 0.0) for v in index.values()),
    )
    fig, ax = _fig_ax(ax, figsize=(7.0, 0.5 * len(params) * max(1, len(index)) / 1.5 + 1.6))
    h = 0.8 / max(len(index), 1)
    y = np.arange(len(params))
    for i, (c, v) in enumerate(index.items()):
        ax.barh(
            y + i * h,
            [v.get(p, np.nan) for p in params],
            height=h,
            color=color_of(c),
            label=label_of(c),
        )
    ax.set_yticks(y + h * (len(index) - 1) / 2, list(params))
    _label(
        ax,
        f"mean |∂{metric}/∂p| × sd(p) / J [1]  (J = mean {metric})",
        "uncertain parameter",
        f"Which parameter drives {metric}: change of J per standard deviation",
        grid="x",
    )
    return fig


def plot_tuning_history(
    histories: Mapping[str, np.ndarray],
    metric: str = "pos_rms",
    metric_unit: str = "m",
    *,
    ax: Any = None,
):
    """The tuning objective (in the tuned metric's unit) per optimiser step, per tuned
    controller."""
    fig, ax = _fig_ax(ax)
    for c, h in histories.items():
        h = np.asarray(h, float)
        ax.plot(np.arange(len(h)), h, "-o", ms=3, color=color_of(c), label=label_of(c))
    _label(
        ax,
        "optimiser step [1]",
        f"training objective J of {metric}{_unit(metric_unit)}",
        "Robust gain tuning",
    )
    return fig


def plot_sobol_indices(indices: Mapping[str, Mapping[str, np.ndarray]], metric: str = "pos_rms"):
    """Sobol first-order (S1) and total (ST) indices with their confidence intervals, one panel
    per controller.

    Args:
        indices: controller -> {names, S1, S1_conf, ST, ST_conf}.
    """
    fig, axes = _row_axes(len(indices), width=5.5, height=3.8)
    for ax, (c, g) in zip(axes, indices.items()):
        x = np.arange(len(g["names"]))
        ax.bar(
            x - 0.2,
            g["S1"],
            0.4,
            yerr=g["S1_conf"],
            color=color_of(c),
            capsize=2,
            label="first order S1",
        )
        ax.bar(
            x + 0.2,
            g["ST"],
            0.4,
            yerr=g["ST_conf"],
            color=color_of(c),
            alpha=0.45,
            hatch="//",
            capsize=2,
            label="total ST",
        )
        ax.set_xticks(x, [str(n) for n in g["names"]], rotation=35, ha="right")
        ax.set_ylabel("Sobol index [1]")
        ax.set_xlabel("uncertain parameter")
        ax.set_title(f"{metric}: {label_of(c)}")
        ax.grid(axis="y", alpha=0.3)
    _figure_legend(fig, axes, fontsize="small")
    return fig


def plot_sweep(
    values: np.ndarray,
    stats: Mapping[str, Mapping[str, np.ndarray]],
    xlabel: str,
    *,
    metric: str = "pos_rms",
    unit: str = "m",
    nominal: float | None = None,
    ax: Any = None,
):
    """A metric's median (solid) and p95 (dashed) against a swept value, per controller.

    Args:
        values: the swept values [n_points].
        stats: controller -> {"p50": [n_points], "p95": [n_points]}.
        nominal: marks the controller's nominal value with a vertical line, if given.
    """
    fig, ax = _fig_ax(ax)
    for c, s in stats.items():
        ax.plot(values, s["p50"], "o-", color=color_of(c), label=f"{label_of(c)} median")
        ax.plot(values, s["p95"], "s--", color=color_of(c), label=f"{label_of(c)} p95")
    if nominal is not None:
        ax.axvline(nominal, color=REFERENCE_COLOR, lw=0.8, ls=":", label="controller's nominal")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"{metric} [{unit}]")
    ax.set_title(f"{metric} across the sweep")
    ax.legend(fontsize=8, **OUTSIDE)
    ax.grid(alpha=0.3)
    return fig


def plot_worst_case_runs(nominal: Mapping[str, Signals], worst: Mapping[str, Signals]):
    """Each controller at its worst plant (dashed) against its nominal run (solid), one colour
    per controller: position error e_pos(t) [m] (left) and the X-Y path [m] (right).

    Args:
        nominal: controller -> nominal-run signals (t, X, Y, Xr, Yr, ex, ey; [K] each).
        worst: controller -> the same signals at that controller's worst plant.
    """
    fig, (a, b) = plt.subplots(1, 2, figsize=(11.0, 4.2), constrained_layout=True)
    ref = next(iter(nominal.values()), None) or next(iter(worst.values()))
    b.plot(ref["Xr"], ref["Yr"], ":", color=REFERENCE_COLOR, lw=1.0, label="reference")
    for runs, ls, tag in ((nominal, "-", "nominal"), (worst, "--", "worst plant")):
        for c, s in runs.items():
            kw = {"color": color_of(c), "ls": ls, "lw": 1.3, "label": f"{label_of(c)}, {tag}"}
            a.plot(s["t"], np.hypot(s["ex"], s["ey"]), **kw)
            b.plot(s["X"], s["Y"], **kw)
    _label(a, "t [s]", "e_pos [m]", "Position error: worst plant vs nominal")
    _label(b, "X [m]", "Y [m]", "Path: worst plant vs nominal")
    _figure_legend(fig, (a, b), fontsize="small")
    return fig


# ----------------------------------------------------------------------------------------
# Requirements: the robustness of every sample, and where the worst sample fails


#: the colour of a violated stretch of time (Okabe-Ito reddish purple: no controller's)
VIOLATION_COLOR = OKABE_ITO[3]


def _rho_edges(values: Sequence[np.ndarray]) -> tuple[float, float]:
    """The x positions that stand for -inf and +inf on a robustness axis: just outside the
    finite values and 0."""
    finite = np.concatenate([np.asarray(v, float)[np.isfinite(v)] for v in values] + [[0.0]])
    lo, hi = float(finite.min()), float(finite.max())
    pad = 0.08 * (hi - lo) if hi > lo else 1.0
    return lo - pad, hi + pad


def plot_rho_distributions(
    rho: Mapping[str, Mapping[str, np.ndarray]],
    titles: Mapping[str, str],
    units: Mapping[str, str],
    *,
    counts: Mapping[str, Mapping[str, tuple[int, int, int]]],
):
    """The ECDF of the robustness ρ of every sample, one panel per requirement, the
    controllers overlaid, ρ = 0 marked: the curve's height just left of 0 is the share of
    samples that fail. Infinite ρ (a boolean formula, or a sample whose status is not ok,
    drawn at −∞ since it fails) sits at the axis' ends, ticked −∞ and +∞.

    Args:
        rho: requirement -> controller -> [n] ρ per sample (not-ok samples at −inf).
        titles: requirement -> panel title.
        units: requirement -> ρ's unit ("" for none).
        counts: requirement -> controller -> (n_fail, of which not ok, n), for the legend.
    """
    names = list(rho)
    fig, axes = _grid_axes(len(names), ncols=min(3, max(len(names), 1)), width=4.6, height=3.4)
    for ax, r in zip(axes, names):
        left, right = _rho_edges(list(rho[r].values()))
        for c, v in rho[r].items():
            x = np.sort(np.clip(np.asarray(v, float), left, right))
            y = np.arange(1, len(x) + 1) / max(len(x), 1)
            n_fail, n_bad, n = counts[r][c]
            label = f"{label_of(c)}: {n_fail}/{n} fail" + (f" ({n_bad} not ok)" if n_bad else "")
            ax.step(
                np.concatenate([[left], x, [right]]),
                np.concatenate([[0.0], y, [1.0]]),
                where="post",
                color=color_of(c),
                lw=1.4,
                label=label,
            )
        ax.axvline(0.0, color=REFERENCE_COLOR, ls="--", lw=1.0)
        ax.set_xlim(left, right)
        room = 0.06 * (right - left)  # no tick label runs into the ends' -inf and +inf
        ticks = [t for t in ax.get_xticks() if left + room < t < right - room]
        ax.set_xticks([left, *ticks, right], ["−∞", *(f"{t:g}" for t in ticks), "+∞"])
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f"ρ{_unit(units.get(r, ''))} (dashed: ρ = 0; < 0 fails)")
        ax.set_ylabel("share of samples with ρ ≤ x")
        ax.set_title(titles.get(r, r), fontsize="small")
        ax.grid(alpha=0.3)
        # below the panel, on no data: the counts are the panel's own
        ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.22))
    fig.suptitle("Robustness ρ of every sample, per requirement")
    return fig


def _spans(ax: Any, intervals: np.ndarray, span: float, label: str) -> None:
    """Shade the time intervals [m, 2]; one too narrow to see is drawn as a line."""
    for i, (a, b) in enumerate(np.asarray(intervals, float)):
        kw = {"color": VIOLATION_COLOR, "label": label if i == 0 else "_"}
        if b - a < 0.004 * span:
            ax.axvline(0.5 * (a + b), lw=1.0, alpha=0.6, **kw)
        else:
            ax.axvspan(a, b, alpha=0.3, lw=0, **kw)


def plot_worst_violations(panels: Sequence[Sequence[Mapping[str, Any] | None]]):
    """The worst sample of each requirement (rows) under each controller (columns): the
    signals its formula reads against time, its predicates' thresholds dashed, and the time
    intervals where the formula is violated shaded.

    Args:
        panels: rows of panels, each None (nothing stored) or a mapping with ``title``,
            ``controller``, ``t`` [N] [s], ``real`` {signal: [N]}, ``bool`` {signal: [N]},
            ``units`` {signal: unit}, ``thresholds`` [(signal, c, absolute)], ``intervals``
            [m, 2] [s].
    """
    nrows, ncols = len(panels), max((len(r) for r in panels), default=1)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(5.6 * ncols, 2.9 * nrows),
        constrained_layout=True,
        squeeze=False,
    )
    styles = ("-", "--", ":", "-.")
    for row, row_axes in zip(panels, axes):
        for p, ax in zip(row, row_axes):
            if p is None:
                ax.set_visible(False)
                continue
            t = np.asarray(p["t"], float)
            span = float(t[-1] - t[0]) if len(t) > 1 else 1.0
            real, flags = p["real"], p["bool"]
            color = color_of(p["controller"])
            for i, (s, v) in enumerate(real.items()):
                ax.plot(t, v, styles[i % 4], color=color, lw=1.1, label=s)
            for s, c, absolute in p["thresholds"]:
                label = f"{s}: {'±' if absolute else ''}{c:g}"
                for level in (c, -c) if absolute and c else (c,):
                    ax.axhline(level, color=REFERENCE_COLOR, ls="--", lw=0.8, label=label)
                    label = "_"
            if real:
                for j, (s, v) in enumerate(flags.items()):  # a strip along the bottom each
                    on = np.asarray(v, bool)
                    y0, kw = (
                        0.02 + 0.06 * j,
                        {"color": OKABE_ITO[2 + j % 2], "label": f"{s} (strip)"},
                    )
                    if on.sum() <= 0.004 * len(on):  # a few instants (corner_exit): marked
                        strip = np.full(on.sum(), y0 + 0.02)
                        ax.plot(t[on], strip, "^", ms=5, transform=ax.get_xaxis_transform(), **kw)
                        continue
                    ax.fill_between(
                        t,
                        y0,
                        y0 + 0.04,
                        where=on,
                        step="post",
                        transform=ax.get_xaxis_transform(),
                        alpha=0.6,
                        lw=0,
                        **kw,
                    )
            else:  # booleans only: each one 0/1
                for j, (s, v) in enumerate(flags.items()):
                    ax.step(t, np.asarray(v, float), where="post", color=color, lw=1.1, ls=styles[j % 4], label=s)  # fmt: skip
                ax.set_yticks([0, 1], ["false", "true"])
            _spans(ax, p["intervals"], span, "violated")
            units = {p["units"].get(s, "") for s in real}
            ax.set_ylabel(f"signal{_unit(units.pop())}" if len(units) == 1 else "signal")
            ax.set_xlabel("t [s]")
            ax.set_title(p["title"], fontsize="small")
            ax.grid(alpha=0.3)
        shown = [a for p, a in zip(row, row_axes) if p is not None]
        if shown:  # one legend per row (one requirement's signals), right of its last panel
            shown[-1].legend(fontsize="x-small", **OUTSIDE)
    fig.suptitle("Worst sample of each requirement (shaded: where its formula is violated)")
    return fig
