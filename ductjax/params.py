"""Parameters: frozen pytrees that describe the robot, the controller gains and the time grid.

Physical values are array leaves, so ``vmap`` (over Monte Carlo samples) and ``grad``
(gain sensitivity) reach them. Values that fix a shape (number of control steps, RK4
substeps, trace decimation) live in :class:`TimeGrid`, which is static. A switch that picks
a model (``PlantParams.load_transfer``) is a static (meta) field: it is part of the pytree
structure, not a leaf, so ``jit`` traces one branch and ``vmap``/``grad`` never see it.

Symbols follow the paper (see ``docs/model.md``); defaults are the table of docs/model.md §6.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

__all__ = [
    "PlantParams",
    "SensorParams",
    "Gains",
    "GAIN_NAMES",
    "GainSet",
    "TimeGrid",
    "ControllerParams",
    "PLANT_UNITS",
    "SENSOR_UNITS",
    "cast",
    "static",
    "is_static",
]


def static(default: Any) -> Any:
    """A dataclass field that is pytree metadata (static under ``jit``), not a leaf."""
    return dataclasses.field(default=default, metadata={"static": True})


def is_static(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("static", False))


def _pytree(cls: type) -> type:
    """Freeze a dataclass and register its fields as pytree leaves, except :func:`static`
    ones, which go to the tree structure."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    return jax.tree_util.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not is_static(f)],
        meta_fields=[f.name for f in fields if is_static(f)],
    )


@_pytree
class PlantParams:
    """The true robot, its brush arm and the brush disturbance (docs/model.md §2, §6).

    The field names are the study-file keys of ``[platform]`` and ``[brush]``.
    """

    # [platform]
    length: Any = 0.30  # L [m], front axle at +L/2, rear at -L/2
    track: Any = 0.23  # W [m]
    wheel_radius: Any = 0.05  # r [m]
    mass: Any = 7.823  # m [kg], total
    inertia: Any = 0.19  # I [kg m^2]
    tool_mass: Any = 1.777  # m_b [kg]
    arm_length: Any = 0.20  # l_arm [m]
    mu_x: Any = 0.10  # longitudinal rolling-resistance coefficient [-]
    mu_y: Any = 0.50  # lateral scrubbing coefficient [-]
    gravity: Any = 9.81  # g [m/s^2]
    friction_eps: Any = 0.01  # eps of the smoothed sign tanh(x/eps) [m/s]
    # The extensions (docs/model.md, "Extensions"). Both are static (pytree metadata, not
    # leaves): each picks a model, so jit traces only the branch in use and with the defaults
    # the compiled program is the one without extensions, bit for bit. (A traced clip at
    # +-inf returns tau exactly, but it changes XLA's fusion and so the last bits of every
    # result, ~1e-15.) The price: no vmap over tau_max (a sweep recompiles per value) and no
    # grad with respect to it (d/d tau_max of a clip is 0 or 1 anyway).
    load_transfer: bool = static(False)  # per-side normal loads from the moment balance
    tau_max: float = static(float("inf"))  # motor torque limit per side [N m]; inf = off
    # [brush]
    arm_frequency: Any = 0.25  # f_arm [Hz]
    arm_phase: Any = 0.0  # psi_arm [rad]
    cm_offset: Any = 0.0  # delta_0 [m], static lateral CM offset (+ = left)
    pressing_force: Any = 20.0  # F_p [N]
    disturbance_fraction: Any = 0.2  # delta [-], d ~ U(-delta, delta) * F_p


PLANT_UNITS: dict[str, str] = {
    "length": "m",
    "track": "m",
    "wheel_radius": "m",
    "mass": "kg",
    "inertia": "kg m^2",
    "tool_mass": "kg",
    "arm_length": "m",
    "mu_x": "1",
    "mu_y": "1",
    "gravity": "m/s^2",
    "friction_eps": "m/s",
    "tau_max": "N m",
    "arm_frequency": "Hz",
    "arm_phase": "rad",
    "cm_offset": "m",
    "pressing_force": "N",
    "disturbance_fraction": "1",
}


@_pytree
class SensorParams:
    """``[sensor]``: Gaussian noise on the pose and velocities the controller measures.

    Standard deviations; all 0 (the default) means the controller reads the exact state and
    the rollout draws no noise at all.
    """

    sigma_xy: Any = 0.0  # on X and Y, each [m]
    sigma_phi: Any = 0.0  # on phi [rad]
    sigma_v: Any = 0.0  # on v [m/s]
    sigma_omega: Any = 0.0  # on omega [rad/s]

    def is_off(self) -> bool:
        """True if every std is exactly 0 (concrete values only: decide it at the edge)."""
        return all(float(getattr(self, f.name)) == 0.0 for f in dataclasses.fields(self))


SENSOR_UNITS: dict[str, str] = {
    "sigma_xy": "m",
    "sigma_phi": "rad",
    "sigma_v": "m/s",
    "sigma_omega": "rad/s",
}


@_pytree
class Gains:
    """Every controller gain (docs/model.md §4, §6). Backstepping ignores the I-PD four.

    Keeping all eight in one pytree gives both controllers the same gradient layout, and the
    I-PD entries of a backstepping gradient are exactly zero.
    """

    k1: Any = 9.0  # [1/s]
    k2: Any = 40.0  # [1/m^2]
    k3: Any = 0.0  # [1/m]
    k4: Any = 20.0  # [1/s]
    kp: Any = 12.0  # I-PD proportional gain [1/s^2]
    Ti: Any = 2.3  # integral time [s]
    Td: Any = 3.0  # derivative time [s]
    eta: Any = 0.1  # derivative filter ratio [-]


#: The gains shared by name between controllers: a controller that reads one of these names
#: takes its value from the study's ``[gains]`` table (docs/model.md, "Controllers").
GAIN_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Gains))


@jax.tree_util.register_pytree_node_class
class GainSet:
    """One controller's gains: an ordered name -> value table that is a pytree.

    Its leaves are the values, in the controller's order, so ``vmap`` and ``grad`` reach
    every gain, a user controller's own ones included; the names are the tree structure.
    Read a gain as ``g.k1`` or ``g["k1"]``.
    """

    __slots__ = ("_values",)

    def __init__(self, values: Any) -> None:
        object.__setattr__(self, "_values", dict(values))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._values)

    def values(self) -> tuple[Any, ...]:
        return tuple(self._values.values())

    def items(self) -> Any:
        return self._values.items()

    def __getattr__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(f"no gain {name!r} (gains: {', '.join(self._values)})") from None

    def __getitem__(self, name: str) -> Any:
        return self._values[name]

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __len__(self) -> int:
        return len(self._values)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("GainSet is immutable")

    def __repr__(self) -> str:
        return f"GainSet({self._values!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, GainSet) and self._values == other._values

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    def replace(self, values: Any) -> GainSet:
        """The same names with new ``values`` (a sequence in :attr:`names` order)."""
        values = list(values)
        if len(values) != len(self._values):
            raise ValueError(f"expected {len(self._values)} gain values, got {len(values)}")
        return GainSet(zip(self._values, values))

    def tree_flatten(self) -> tuple[tuple[Any, ...], tuple[str, ...]]:
        return tuple(self._values.values()), tuple(self._values)

    @classmethod
    def tree_unflatten(cls, names: tuple[str, ...], leaves: Any) -> GainSet:
        return cls(zip(names, leaves))


@_pytree
class ControllerParams:
    """What a controller knows: its own gains, its nominal plant model and its period.

    ``gains`` is a :class:`GainSet` of the controller's gains (``Controller.gains`` order).

    ``model`` is the *nominal* robot: the controller uses its mass, inertia, geometry and
    friction, with W_R = W_L = W/2, and knows nothing of the CM shift or the brush (docs/model.md §4).
    """

    gains: GainSet
    model: PlantParams
    dt: Any  # control period [s]


@dataclasses.dataclass(frozen=True)
class TimeGrid:
    """The static time grid (docs/model.md §5): N control steps of ``dt``, ``substeps`` RK4 steps each.

    ``trace_every`` keeps every trace_every-th control step in the recorded signals.
    """

    n_steps: int = 6000
    dt: float = 0.01
    substeps: int = 10
    trace_every: int = 1

    @property
    def n_kept(self) -> int:
        """Number of kept steps K = ceil(N / trace_every)."""
        return -(-self.n_steps // self.trace_every)

    @property
    def horizon(self) -> float:
        return self.n_steps * self.dt


def cast(tree: Any, dtype: Any) -> Any:
    """Every leaf of ``tree`` as a ``dtype`` array (float32 or float64 study mode)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), tree)
