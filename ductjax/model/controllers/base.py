"""The controller interface: an object that describes itself and is a pair of pure functions
with no hidden state (cf. optax's ``GradientTransformation``).

    Controller(name=..., label=..., init=..., step=..., gains={...})
    init(params) -> cstate
    step(cstate, obs, ref, params) -> (torque, cstate, info)

``obs`` is the measured :class:`~ductjax.model.plant.PlantState` at t_k, ``ref`` the
:class:`~ductjax.model.reference.RefSample` at t_k and ``params`` a
:class:`~ductjax.model.params.ControllerParams` whose ``gains`` is a
:class:`~ductjax.model.params.GainSet` of this controller's gains. ``torque`` is (tau_R, tau_L)
[N m], shape [2], held over [t_k, t_k + dt). ``info`` is a :class:`ControlInfo` that the
metrics read (docs/model.md: vel_rms and omega_rms are taken against the velocity command v_c).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

__all__ = ["Controller", "ControlInfo"]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
#: names a controller may not take: they are groups of the results file beside the controllers
#: (docs/model.md, "Results file")
RESERVED_NAMES = frozenset({"paired"})


class ControlInfo(NamedTuple):
    """What a controller reports at each sample, besides its torque."""

    vc1: Any  # linear velocity command v_c1 [m/s]
    vc2: Any  # angular velocity command v_c2 [rad/s]


@dataclasses.dataclass(frozen=True, eq=False)
class Controller:
    """A digital controller: its name, its label, its gains and its two pure functions.

    Attributes:
        name: the name in the results file and on the command line (an identifier).
        label: the name in figures and the report.
        init: ``init(params) -> cstate``.
        step: ``step(cstate, obs, ref, params) -> (torque [2] N m, cstate, ControlInfo)``.
        gains: gain name -> default value, in the order sensitivity and tuning report them.
            A name among :data:`ductjax.model.params.GAIN_NAMES` (k1 ... eta) is shared: a study
            reads it from ``[gains]``; any other is the controller's own, read from
            ``[gains.<name>]``.

    Equality and hashing are by identity: the object is a static argument of ``jit``, so one
    controller compiles once.
    """

    name: str
    label: str
    init: Callable[[Any], Any]
    step: Callable[[Any, Any, Any, Any], tuple[Any, Any, ControlInfo]]
    gains: Mapping[str, float]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ValueError(f"controller name must be an identifier, got {self.name!r}")
        if self.name in RESERVED_NAMES:
            raise ValueError(f"controller name {self.name!r} is reserved")
        if not callable(self.init) or not callable(self.step):
            raise ValueError(f"controller {self.name}: init and step must be callables")
        gains = dict(self.gains)
        for k, v in gains.items():
            if not isinstance(k, str) or not _NAME.match(k):
                raise ValueError(f"controller {self.name}: gain name {k!r} is not an identifier")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(
                    f"controller {self.name}: gain {k} default must be a finite number, got {v!r}"
                )
        object.__setattr__(self, "gains", {k: float(v) for k, v in gains.items()})
        object.__setattr__(self, "label", str(self.label or self.name))

    @property
    def gain_names(self) -> tuple[str, ...]:
        return tuple(self.gains)

    def __repr__(self) -> str:
        return f"Controller(name={self.name!r}, gains={list(self.gains)})"
