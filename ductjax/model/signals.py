"""The per-control-step signals that requirement formulas read (docs/model.md, "Requirements
as formulas"): one registry naming each signal, its unit, its kind, what it means and how it
is computed from the control step's true state, reference, tracking error and torques.

The rollout (:mod:`ductjax.model.rollout`) evaluates, at every control step k = 0..N-1 (t_k = k dt,
before the step's integration, like :class:`ductjax.model.rollout.Signals`), the signals that the
study's formulas name, and only those; :mod:`ductjax.model.stl` then gives each formula's
robustness from the [N] arrays. Which signals a study has depends on it (:func:`available`):
``saturated`` only where ``[platform] tau_max`` is finite, the corner flags only on a
``duct_route`` path, the wall distances only where it also sets ``duct_width``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

from ductjax.base.lazyjax import jnp
from ductjax.model.metrics import safe_sqrt
from ductjax.model.plant import PlantState, at_limit
from ductjax.model.reference import DuctRoute, RefSample
from ductjax.model.tracking import TrackingError

__all__ = ["Step", "Signal", "SIGNALS", "RHO_PREFIX", "available", "evaluate", "units"]

#: A formula requirement's robustness rho (at t = 0, one per sample) rides with a chunk's
#: metrics under the key RHO_PREFIX + its name, from the compiled study to the verdicts
#: (:mod:`ductjax.engine.verdicts`); the results file keeps it in ``/requirements/<controller>/<name>/rho``.
RHO_PREFIX = "rho:"


class Step(NamedTuple):
    """What one control step k knows: every field a scalar but ``tau`` and ``tau_cmd`` [2]."""

    t: Any  # t_k [s]
    dt: Any  # the control period [s]
    state: PlantState  # the true state at t_k
    ref: RefSample  # the reference at t_k
    e: TrackingError  # the body-frame tracking error at the true state
    ev: Any  # v_c1 - v [m/s]
    eomega: Any  # v_c2 - omega [rad/s]
    tau: Any  # the applied (clipped) torque held over [t_k, t_k + dt) [N m]
    tau_cmd: Any  # the controller's torque before the clip [N m]
    plant: Any  # the true PlantParams
    path: Any  # the reference path


@dataclass(frozen=True)
class Signal:
    """One signal: its unit, kind ("real" or "bool", as :func:`ductjax.model.stl.compile` takes
    it), meaning, and value at a control step."""

    unit: str
    kind: str
    meaning: str
    value: Callable[[Step], Any]


def _track_points(s: Step) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
    """The outer edges of the left and right track: (X, Y) -+ (W/2) (sin phi, -cos phi)."""
    half = 0.5 * s.plant.track
    c, sn = jnp.cos(s.state.phi), jnp.sin(s.state.phi)
    return (s.state.X - half * sn, s.state.Y + half * c), (
        s.state.X + half * sn,
        s.state.Y - half * c,
    )


def _wall(s: Step, side: int) -> Any:
    """Signed distance [m] from one track's outer edge to the nearer duct wall: w/2 - |d|,
    d the edge's lateral offset from the centre line (negative: through the wall)."""
    x, y = _track_points(s)[side]
    return 0.5 * s.path.duct_width - jnp.abs(s.path.lateral_offset(x, y, s.t))


SIGNALS: dict[str, Signal] = {
    "t": Signal("s", "real", "time t_k = k dt", lambda s: s.t),
    "e_pos": Signal(
        "m",
        "real",
        "position error sqrt(e_x^2 + e_y^2), as in the metrics (pos_max is its max)",
        lambda s: safe_sqrt(s.e.ex * s.e.ex + s.e.ey * s.e.ey),
    ),
    "ex": Signal("m", "real", "along-track error e_x, body frame (eq. 12)", lambda s: s.e.ex),
    "ey": Signal("m", "real", "cross-track error e_y, body frame (eq. 12)", lambda s: s.e.ey),
    "ephi": Signal("rad", "real", "heading error phi_r - phi, wrapped", lambda s: s.e.ephi),
    "ev": Signal("m/s", "real", "velocity error v_c1 - v", lambda s: s.ev),
    "eomega": Signal("rad/s", "real", "yaw-rate error v_c2 - omega", lambda s: s.eomega),
    "tau_R": Signal("N m", "real", "applied right torque (after the clip)", lambda s: s.tau[0]),
    "tau_L": Signal("N m", "real", "applied left torque (after the clip)", lambda s: s.tau[1]),
    "v": Signal("m/s", "real", "speed v of the true state", lambda s: s.state.v),
    "omega": Signal("rad/s", "real", "yaw rate omega of the true state", lambda s: s.state.omega),
    "saturated": Signal(
        "",
        "bool",
        "either commanded torque at or past tau_max (as sat_fraction counts it)",
        lambda s: at_limit(s.plant, s.tau_cmd),
    ),
    "wall_left": Signal(
        "m",
        "real",
        "signed distance from the left track's outer edge to the nearer duct wall",
        lambda s: _wall(s, 0),
    ),
    "wall_right": Signal(
        "m",
        "real",
        "signed distance from the right track's outer edge to the nearer duct wall",
        lambda s: _wall(s, 1),
    ),
    "wall_clearance": Signal(
        "m", "real", "min(wall_left, wall_right)", lambda s: jnp.minimum(_wall(s, 0), _wall(s, 1))
    ),
    "in_corner": Signal(
        "", "bool", "the reference is in a corner fillet at t_k", lambda s: s.path.in_corner(s.t)
    ),
    "corner_exit": Signal(
        "",
        "bool",
        "the reference left a corner between t_(k-1) and t_k (false at k = 0)",
        lambda s: s.path.in_corner(s.t - s.dt) & ~s.path.in_corner(s.t) & (s.t > 0),
    ),
}


def available(path: Any, tau_max: float) -> dict[str, str]:
    """The signals a study has: name -> kind, for :func:`ductjax.model.stl.compile`."""
    out = {}
    for name, sig in SIGNALS.items():
        if name == "saturated" and math.isinf(tau_max):
            continue
        if name in ("in_corner", "corner_exit") and not isinstance(path, DuctRoute):
            continue
        if name.startswith("wall_") and not (isinstance(path, DuctRoute) and path.duct_width > 0):
            continue
        out[name] = sig.kind
    return out


def evaluate(names: tuple[str, ...], step: Step) -> tuple[Any, ...]:
    """The values of the signals ``names`` at one control step."""
    return tuple(SIGNALS[n].value(step) for n in names)


def units() -> Mapping[str, str]:
    """Signal name -> unit."""
    return {k: v.unit for k, v in SIGNALS.items()}
