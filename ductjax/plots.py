"""Figures. Each plot function takes data (never computes it), an optional ``ax`` and returns
the figure. The palette is Okabe-Ito (colour-blind safe) and a controller has the same colour
in every figure."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "CONTROLLER_COLORS",
    "CONTROLLER_LABELS",
    "REFERENCE_COLOR",
    "color_of",
    "label_of",
    "plot_trajectory",
    "plot_velocity_error",
    "plot_posture_angle",
    "plot_motor_torque",
    "plot_position_error",
    "nominal_figures",
    "save_figure",
    "plot_elasticity_tornado",
    "plot_parameter_sensitivity",
    "plot_tuning_history",
]

# Okabe & Ito (2008)
OKABE_ITO = ["#E69F00", "#0072B2", "#009E73", "#CC79A7", "#D55E00", "#56B4E9", "#F0E442"]
CONTROLLER_COLORS = {"backstepping": "#E69F00", "backstepping_ipd": "#0072B2"}
CONTROLLER_LABELS = {"backstepping": "backstepping", "backstepping_ipd": "backstepping + I-PD"}
REFERENCE_COLOR = "#000000"

Signals = Mapping[str, np.ndarray]


def color_of(controller: str) -> str:
    if controller in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[controller]
    return OKABE_ITO[2 + sum(map(ord, controller)) % (len(OKABE_ITO) - 2)]


def label_of(controller: str) -> str:
    return CONTROLLER_LABELS.get(controller, controller)


def _fig_ax(ax: Any = None, figsize=(7.0, 4.0)):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
        return fig, ax
    return ax.figure, ax


def plot_trajectory(runs: Mapping[str, Signals], ax: Any = None):
    """Fig. 6a: the reference path and each controller's path in the plane [m]."""
    fig, ax = _fig_ax(ax)
    first = next(iter(runs.values()))
    ax.plot(first["Xr"], first["Yr"], "--", color=REFERENCE_COLOR, lw=1.2, label="reference")
    for c, s in runs.items():
        ax.plot(s["X"], s["Y"], color=color_of(c), lw=1.4, label=label_of(c))
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_title("Trajectory")
    ax.legend()
    ax.grid(alpha=0.3)
    return fig


def plot_velocity_error(runs: Mapping[str, Signals], axes: Any = None):
    """Fig. 6b: velocity errors v_c1 - v [m/s] and v_c2 - omega [rad/s] over time."""
    if axes is None:
        fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True, constrained_layout=True)
    fig = axes[0].figure
    for c, s in runs.items():
        axes[0].plot(s["t"], s["ev"], color=color_of(c), lw=1.0, label=label_of(c))
        axes[1].plot(s["t"], s["eomega"], color=color_of(c), lw=1.0, label=label_of(c))
    axes[0].set_ylabel("v_c1 − v [m/s]")
    axes[1].set_ylabel("v_c2 − ω [rad/s]")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("Velocity error")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(loc="upper right")
    return fig


def plot_posture_angle(runs: Mapping[str, Signals], ax: Any = None):
    """Fig. 6c: heading phi and reference heading phi_r over time [rad]."""
    fig, ax = _fig_ax(ax)
    first = next(iter(runs.values()))
    ax.plot(first["t"], first["phir"], "--", color=REFERENCE_COLOR, lw=1.2, label="reference φ_r")
    for c, s in runs.items():
        ax.plot(s["t"], s["phi"], color=color_of(c), lw=1.2, label=label_of(c))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("φ [rad]")
    ax.set_title("Posture angle")
    ax.legend()
    ax.grid(alpha=0.3)
    return fig


def plot_motor_torque(runs: Mapping[str, Signals], axes: Any = None):
    """Fig. 6d: right and left motor torques over time [N m]."""
    if axes is None:
        fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True, constrained_layout=True)
    fig = axes[0].figure
    for c, s in runs.items():
        axes[0].plot(s["t"], s["tau_R"], color=color_of(c), lw=0.8, label=label_of(c))
        axes[1].plot(s["t"], s["tau_L"], color=color_of(c), lw=0.8, label=label_of(c))
    axes[0].set_ylabel("τ_R [N m]")
    axes[1].set_ylabel("τ_L [N m]")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("Motor torque")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(loc="upper right")
    return fig


def plot_position_error(runs: Mapping[str, Signals], ax: Any = None):
    """Fig. 7: position error e_pos = sqrt(e_x^2 + e_y^2) over time [m], all controllers."""
    fig, ax = _fig_ax(ax)
    for c, s in runs.items():
        ax.plot(s["t"], np.hypot(s["ex"], s["ey"]), color=color_of(c), lw=1.2, label=label_of(c))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("e_pos [m]")
    ax.set_title("Position error")
    ax.legend()
    ax.grid(alpha=0.3)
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
    return [save_figure(fn(runs), out_dir / f"{name}.{fmt}") for name, fn in NOMINAL_FIGURES.items()]


# ----------------------------------------------------------------------------------------
# /sensitivity and /tuning (groups as nested dicts: ``Results.extra`` or ``.tree()``)


def plot_elasticity_tornado(group: Mapping[str, Any], controller: str, ax: Any = None):
    """Elasticities g dJ/dg / J of one controller's gains, largest |E| on top; gains with a
    zero gradient (the I-PD gains of plain backstepping) are left out."""
    names = [str(n) for n in group["gain_names"]]
    e, grad = np.asarray(group["elasticity"]), np.asarray(group["grad"])
    keep = [i for i in np.argsort(-np.abs(e)) if grad[i] != 0][::-1]
    fig, ax = _fig_ax(ax, figsize=(6.0, 0.4 * len(keep) + 1.5))
    ax.barh([names[i] for i in keep], e[keep], color=color_of(controller))
    ax.axvline(0.0, color="k", lw=0.8)
    metric = group.get("attrs", {}).get("metric", "J")
    ax.set_xlabel(f"elasticity of mean {metric}  (g/J) dJ/dg [-]")
    ax.set_title(f"Gain sensitivity: {label_of(controller)}")
    ax.grid(alpha=0.3, axis="x")
    return fig


def plot_parameter_sensitivity(groups: Mapping[str, Mapping[str, Any]], ax: Any = None):
    """Mean |dm/dp| over the samples for each uncertain parameter, one bar per controller
    (log scale: the parameters have different units)."""
    fig, ax = _fig_ax(ax, figsize=(7.5, 4.0))
    params = sorted(k for k in next(iter(groups.values()))["param_grad"] if k != "attrs")
    width = 0.8 / max(len(groups), 1)
    x = np.arange(len(params))
    for j, (c, g) in enumerate(groups.items()):
        means = [float(np.nanmean(np.abs(g["param_grad"][k]))) for k in params]
        ax.bar(x + (j - (len(groups) - 1) / 2) * width, means, width, color=color_of(c),
               label=label_of(c))
    ax.set_xticks(x, params, rotation=30, ha="right")
    ax.set_yscale("log")
    metric = next(iter(groups.values())).get("attrs", {}).get("metric", "m")
    ax.set_ylabel(f"mean |d {metric} / d p| [per unit of p]")
    ax.set_title("Local robustness sensitivity to the uncertain parameters")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    return fig


def plot_tuning_history(group: Mapping[str, Any], controller: str, ax: Any = None):
    """The training objective per optimiser step; the kept (tuned) iterate is marked."""
    h = np.asarray(group["history"])
    best = int(group.get("attrs", {}).get("tuned_step", int(np.argmin(h))))
    fig, ax = _fig_ax(ax)
    ax.plot(np.arange(len(h)), h, "o-", ms=3, color=color_of(controller),
            label=label_of(controller))
    ax.plot([best], [h[best]], "*", ms=12, color="k", label=f"tuned (step {best})")
    ax.set_xlabel("step")
    ax.set_ylabel("training objective")
    ax.set_title("Robust tuning: mean + lambda CVaR_0.9 + mu effort")
    ax.legend()
    ax.grid(alpha=0.3)
    return fig
