"""The controller interface: an (init, step) pair with no hidden state (cf. optax's
``GradientTransformation``).

    init(params) -> cstate
    step(cstate, obs, ref, params) -> (torque, cstate, info)

``obs`` is the measured :class:`~ductjax.plant.PlantState` at t_k, ``ref`` the
:class:`~ductjax.reference.RefSample` at t_k and ``params`` a
:class:`~ductjax.params.ControllerParams`. ``torque`` is (tau_R, tau_L) [N m], shape [2], held
over [t_k, t_k + dt). ``info`` is a :class:`ControlInfo` that the metrics read (spec §7:
vel_rms and omega_rms are taken against the velocity command v_c).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

__all__ = ["Controller", "ControlInfo"]


class ControlInfo(NamedTuple):
    """What a controller reports at each sample, besides its torque."""

    vc1: Any  # linear velocity command v_c1 [m/s]
    vc2: Any  # angular velocity command v_c2 [rad/s]


class Controller(NamedTuple):
    """A digital controller as a pair of pure functions."""

    init: Callable[[Any], Any]
    step: Callable[[Any, Any, Any, Any], tuple[Any, Any, ControlInfo]]
