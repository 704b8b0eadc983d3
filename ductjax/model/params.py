"""Parameters: frozen pytrees that describe the robot, the controller gains and the time grid.

Physical values are array leaves, so ``vmap`` (over Monte Carlo samples) and ``grad``
(gain sensitivity) reach them. Values that fix a shape (number of control steps, RK4
substeps, trace decimation) live in :class:`TimeGrid`, which is static. A switch that picks
a model (``PlantParams.load_transfer``) is a static (meta) field: it is part of the pytree
structure, not a leaf, so ``jit`` traces one branch and ``vmap``/``grad`` never see it.

Symbols follow the paper (see ``docs/model.md``); defaults are the table of docs/model.md §6.

Every study parameter (a ``[platform]``, ``[brush]``, ``[sensor]`` or ``[gains]`` key) is
declared once, as its dataclass field: :func:`param` gives the field its default and the
parameter's :class:`Param` (section, unit, bound, doc). :data:`PARAMETERS` collects them;
the study file parser, the results file and the report read them from there
(docs/model.md §9).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Literal

from ductjax.base import lazyjax
from ductjax.base.lazyjax import jax, jnp

__all__ = [
    "PlantParams",
    "SensorParams",
    "Gains",
    "GAIN_NAMES",
    "GainSet",
    "TimeGrid",
    "ControllerParams",
    "Param",
    "param",
    "PARAMETERS",
    "STREAM_ORDER",
    "POSITIVE",
    "NONNEG",
    "FINITE",
    "satisfies",
    "section_keys",
    "units",
    "cast",
    "is_static",
]


def is_static(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("static", False))


# The bounds of a parameter's values (docs/model.md §9); the strings are those of the study
# file's error messages ("must be > 0").
POSITIVE, NONNEG, FINITE = "> 0", ">= 0", "finite"


def satisfies(value: float, bound: str) -> bool:
    """Whether ``value`` keeps ``bound``: > 0, >= 0, or any value for "finite" (finiteness
    itself is the study file's type check)."""
    return value > 0 if bound == POSITIVE else value >= 0 if bound == NONNEG else True


@dataclasses.dataclass(frozen=True)
class Param:
    """One study parameter: a key of the study file and a field of its dataclass.

    ``bound`` is :data:`POSITIVE`, :data:`NONNEG` or :data:`FINITE` for a number and None
    for a switch (a bool); ``inf_ok``: +inf is a valid value (it turns the option off).
    """

    name: str
    section: Literal["platform", "brush", "sensor", "gains"]
    unit: str
    bound: str | None
    default: Any
    doc: str
    inf_ok: bool = False


def param(
    default: Any,
    section: str,
    unit: str,
    *,
    bound: str | None,
    doc: str,
    inf_ok: bool = False,
    static: bool = False,
) -> Any:
    """A dataclass field that declares a study parameter: its :class:`Param` goes in the
    field's metadata, its name and default are the field's. ``static``: the field is pytree
    metadata (static under ``jit``), not a leaf."""
    declared = {"section": section, "unit": unit, "bound": bound, "doc": doc, "inf_ok": inf_ok}
    return dataclasses.field(default=default, metadata={"static": static, "param": declared})


def _pytree(cls: type) -> type:
    """Freeze a dataclass and register its fields as pytree leaves, except the static ones
    (``param(..., static=True)``), which go to the tree structure."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    return lazyjax.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not is_static(f)],
        meta_fields=[f.name for f in fields if is_static(f)],
    )


@_pytree
class PlantParams:
    """The true robot, its brush arm and the brush disturbance (docs/model.md §2, §6).

    The field names are the study-file keys of ``[platform]`` and ``[brush]``; each field
    declares its parameter (:func:`param`).
    """

    # [platform]
    length: Any = param(
        0.30, "platform", "m", bound=POSITIVE, doc="L, front axle at +L/2, rear at -L/2"
    )
    track: Any = param(0.23, "platform", "m", bound=POSITIVE, doc="W")
    wheel_radius: Any = param(0.05, "platform", "m", bound=POSITIVE, doc="r")
    mass: Any = param(7.823, "platform", "kg", bound=POSITIVE, doc="m, total")
    inertia: Any = param(0.19, "platform", "kg m^2", bound=POSITIVE, doc="I")
    tool_mass: Any = param(1.777, "platform", "kg", bound=NONNEG, doc="m_b")
    arm_length: Any = param(0.20, "platform", "m", bound=NONNEG, doc="l_arm")
    mu_x: Any = param(
        0.10, "platform", "1", bound=NONNEG, doc="longitudinal rolling-resistance coefficient"
    )
    mu_y: Any = param(0.50, "platform", "1", bound=NONNEG, doc="lateral scrubbing coefficient")
    gravity: Any = param(9.81, "platform", "m/s^2", bound=POSITIVE, doc="g")
    friction_eps: Any = param(
        0.01, "platform", "m/s", bound=POSITIVE, doc="eps of the smoothed sign tanh(x/eps)"
    )
    # The extensions (docs/model.md, "Extensions"). Both are static (pytree metadata, not
    # leaves): each picks a model, so jit traces only the branch in use and with the defaults
    # the compiled program is the one without extensions, bit for bit. (A traced clip at
    # +-inf returns tau exactly, but it changes XLA's fusion and so the last bits of every
    # result, ~1e-15.) The price: no vmap over tau_max (a sweep recompiles per value) and no
    # grad with respect to it (d/d tau_max of a clip is 0 or 1 anyway).
    load_transfer: bool = param(
        False,
        "platform",
        "",
        bound=None,
        doc="per-side normal loads from the moment balance",
        static=True,
    )
    tau_max: float = param(
        float("inf"),
        "platform",
        "N m",
        bound=POSITIVE,
        doc="motor torque limit per side; inf = off",
        inf_ok=True,
        static=True,
    )
    # [brush]
    arm_frequency: Any = param(0.25, "brush", "Hz", bound=NONNEG, doc="f_arm")
    arm_phase: Any = param(0.0, "brush", "rad", bound=FINITE, doc="psi_arm")
    cm_offset: Any = param(
        0.0, "brush", "m", bound=FINITE, doc="delta_0, static lateral CM offset, + left"
    )
    pressing_force: Any = param(20.0, "brush", "N", bound=NONNEG, doc="F_p")
    disturbance_fraction: Any = param(
        0.2, "brush", "1", bound=NONNEG, doc="delta, d ~ U(-delta, delta) F_p"
    )


@_pytree
class SensorParams:
    """``[sensor]``: Gaussian noise on the pose and velocities the controller measures.

    Standard deviations; all 0 (the default) means the controller reads the exact state and
    the rollout draws no noise at all.
    """

    sigma_xy: Any = param(0.0, "sensor", "m", bound=NONNEG, doc="on X and Y, each")
    sigma_phi: Any = param(0.0, "sensor", "rad", bound=NONNEG, doc="on phi")
    sigma_v: Any = param(0.0, "sensor", "m/s", bound=NONNEG, doc="on v")
    sigma_omega: Any = param(0.0, "sensor", "rad/s", bound=NONNEG, doc="on omega")

    def is_off(self) -> bool:
        """True if every std is exactly 0 (concrete values only: decide it at the edge)."""
        return all(float(getattr(self, f.name)) == 0.0 for f in dataclasses.fields(self))


@_pytree
class Gains:
    """Every controller gain (docs/model.md §4, §6). Backstepping ignores the I-PD four.

    Keeping all eight in one pytree gives both controllers the same gradient layout, and the
    I-PD entries of a backstepping gradient are exactly zero.
    """

    k1: Any = param(9.0, "gains", "1/s", bound=FINITE, doc="backstepping")
    k2: Any = param(40.0, "gains", "1/m^2", bound=FINITE, doc="backstepping")
    k3: Any = param(0.0, "gains", "1/m", bound=FINITE, doc="backstepping")
    k4: Any = param(20.0, "gains", "1/s", bound=FINITE, doc="backstepping")
    kp: Any = param(12.0, "gains", "1/s^2", bound=FINITE, doc="I-PD proportional gain")
    Ti: Any = param(2.3, "gains", "s", bound=POSITIVE, doc="I-PD integral time")
    Td: Any = param(3.0, "gains", "s", bound=NONNEG, doc="I-PD derivative time")
    eta: Any = param(0.1, "gains", "1", bound=NONNEG, doc="I-PD derivative filter ratio")


#: The gains shared by name between controllers: a controller that reads one of these names
#: takes its value from the study's ``[gains]`` table (docs/model.md, "Controllers").
GAIN_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Gains))


def _declared(*classes: type) -> dict[str, Param]:
    """The :class:`Param` of every field of ``classes``, by name; a field without one, or a
    name declared twice, is an error."""
    out: dict[str, Param] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            if "param" not in f.metadata:
                raise TypeError(f"{cls.__name__}.{f.name}: declare it with params.param()")
            if f.name in out:
                raise TypeError(f"{cls.__name__}.{f.name}: a parameter of that name exists")
            out[f.name] = Param(name=f.name, default=f.default, **f.metadata["param"])
    return out


#: Every study parameter, name -> :class:`Param`, in the order of the dataclass fields
#: (PlantParams, SensorParams, Gains): the order of each section's keys in a study file.
PARAMETERS: Mapping[str, Param] = MappingProxyType(_declared(PlantParams, SensorParams, Gains))

#: The parameters that a study can draw ([uncertainty] keys), in random-stream order:
#: parameter j of this tuple is drawn from fold_in(plant_key, j) (docs/model.md §8), so its
#: position fixes every study's draws. It is an engine invariant: never reorder it or insert
#: into it; a new uncertain parameter goes at the end. (load_transfer and tau_max are static
#: options, not uncertain.)
STREAM_ORDER: tuple[str, ...] = (
    "length",
    "track",
    "wheel_radius",
    "mass",
    "inertia",
    "tool_mass",
    "arm_length",
    "mu_x",
    "mu_y",
    "gravity",
    "friction_eps",
    "arm_frequency",
    "arm_phase",
    "cm_offset",
    "pressing_force",
    "disturbance_fraction",
)


def section_keys(section: str) -> tuple[str, ...]:
    """The keys of study-file section ``section`` ("platform", "brush", "sensor", "gains")."""
    return tuple(p.name for p in PARAMETERS.values() if p.section == section)


def units() -> dict[str, str]:
    """Parameter name -> unit ("1" for a dimensionless number, "" for a switch)."""
    return {p.name: p.unit for p in PARAMETERS.values()}


@lazyjax.register_pytree_node_class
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
        if name == "_values" or (name.startswith("__") and name.endswith("__")):
            raise AttributeError(name)  # before __init__ (copy, pickle): not a gain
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

    def __reduce__(self) -> tuple:
        return (GainSet, (self._values,))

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
