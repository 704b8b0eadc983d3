"""Study files (docs/model.md §9): parsed with tomllib into typed, frozen config objects, validated here
and nowhere else.

Every key is optional; an empty file is a valid study. A wrong key, type or value raises
:class:`StudyError` whose one-line message names the key; the CLI turns it into exit status 2
before anything runs or is written.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ductjax.model.controllers import (
    Controller,
    ControllerNotFound,
    ControllerSignatureError,
    check_signature,
    is_external,
    resolve,
)
from ductjax.model.distributions import DISTRIBUTIONS, Distribution, Uniform
from ductjax.model.metrics import VALUE
from ductjax.model.metrics import names as metric_names
from ductjax.model.params import (
    GAIN_NAMES,
    NONNEG,
    PARAMETERS,
    POSITIVE,
    STREAM_ORDER,
    ControllerParams,
    Gains,
    GainSet,
    PlantParams,
    SensorParams,
    satisfies,
    section_keys,
)
from ductjax.model.reference import PATHS

if TYPE_CHECKING:
    from ductjax.model.stl import Monitor

__all__ = [
    "StudyError",
    "StudySection",
    "TimeSection",
    "SensitivitySection",
    "TuningSection",
    "RequirementsSection",
    "WorstCaseSection",
    "RareSection",
    "StopWhen",
    "Uncertain",
    "StudyConfig",
    "StudyPath",
    "apply_overrides",
    "did_you_mean",
    "load_study",
    "to_toml",
    "DEFAULT_UNCERTAINTY",
]


class StudyError(ValueError):
    """A study file that cannot run; the message is one line and names the key."""

    def __init__(self, message: str) -> None:
        # One line whatever a key or value holds: control characters are shown escaped.
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in message))


def did_you_mean(word: str, allowed: Any) -> str:
    """The hint "did you mean X? " for the allowed name closest to a misspelt ``word``, or ""."""
    import difflib

    close = difflib.get_close_matches(str(word), [str(a) for a in allowed], n=1, cutoff=0.6)
    return f"did you mean {close[0]}? " if close else ""


class StudyPath(str):
    """A study file's path that carries the command line's ``--set SECTION.KEY=VALUE``
    changes, which :func:`load_study` applies to the parsed file before validating it; in
    every message it reads as the path."""

    overrides: tuple[str, ...]

    def __new__(cls, path: str | os.PathLike, *, overrides: Any = ()) -> StudyPath:
        self = super().__new__(cls, os.fspath(path))
        self.overrides = tuple(overrides)
        return self


def _override_value(text: str) -> Any:
    """A ``--set`` value: TOML (``64``, ``2.5``, ``true``, ``"x"``, ``[1, 2]``,
    ``{ uniform = [0.3, 0.7] }``), or else the bare text as a string (``duct_route``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: Mapping[str, Any], overrides: Any) -> dict[str, Any]:
    """The study table ``raw`` with each ``"SECTION.KEY=VALUE"`` of ``overrides`` set (a
    dotted key reaches into a sub-table: ``gains.backstepping.k1=2``); ``raw`` is left as it
    is. The keys and values are validated afterwards, like the file's.

    Raises:
        StudyError: an entry that is not ``SECTION.KEY=VALUE``, or one whose key runs into
            a value that is not a table.
    """

    def copy(t: Any) -> Any:
        return {k: copy(v) for k, v in t.items()} if isinstance(t, Mapping) else t

    out = copy(raw)
    for item in overrides:
        key, eq, text = str(item).partition("=")
        path = [p.strip() for p in key.split(".")]
        if not eq or len(path) < 2 or not all(path):
            raise StudyError(f"--set {item}: expected SECTION.KEY=VALUE, e.g. study.n_samples=64")
        table = out
        for i, part in enumerate(path[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                where = ".".join(path[: i + 1])
                raise StudyError(f"--set {item}: {where} is a value, not a table")
        table[path[-1]] = _override_value(text.strip())
    return out


# The [platform], [brush], [sensor] and [gains] keys, their bounds and units are declared
# once, in ductjax.model.params.PARAMETERS; the uncertain ones, in random-stream order, are
# ductjax.model.params.STREAM_ORDER (docs/model.md §8, §9).


@dataclasses.dataclass(frozen=True)
class StopWhen:
    """``[study] stop_when``: stop ``run`` after the chunk at which this holds (n_samples is
    then the cap). ``kind`` "ci_halfwidth": the 95% bootstrap CI of the mean of metric
    ``name`` is at most ``target`` wide on each side, for every controller; "p_fail_upper":
    requirement ``name`` (a metric of ``[requirements]`` or "all") is certified below
    ``target`` (one-sided upper bound < target) or shown above it (two-sided lower bound >
    target), for every controller."""

    kind: str
    name: str
    target: float

    def as_table(self) -> dict[str, Any]:
        key = "metric" if self.kind == "ci_halfwidth" else "requirement"
        return {key: self.name, self.kind: self.target}


@dataclasses.dataclass(frozen=True)
class StudySection:
    """``[study]``: what to run and what to keep."""

    name: str = "study"
    seed: int = 0
    n_samples: int = 1000
    # Each entry is a built-in name or "module:attribute"; the first is the baseline of the
    # paired comparisons (docs/model.md, "Controllers").
    controllers: tuple[str, ...] = ("backstepping", "backstepping_ipd")
    # The folder put on sys.path to import "module:attribute" entries. In a study file it
    # defaults to the file's folder (a relative one is taken from there); the resolved config
    # holds it absolute, so that a results file names where its controllers came from.
    controller_path: str = ""
    chunk_size: int = 256
    trace_samples: int = 16  # clamped to n_samples
    trace_every: int = 10
    store_errors: bool = True
    dtype: str = "float64"
    out: str = ""  # "" means results/<name>/<name>.h5
    stop_when: StopWhen | None = None  # stop once precise enough (n_samples is the cap)
    sampling: str = "random"  # or "sobol": scrambled Sobol points for the plant parameters
    qmc_replicates: int = 8  # independent scrambles of "sobol"; sample i is in i mod R


@dataclasses.dataclass(frozen=True)
class TimeSection:
    """``[time]``: horizon T [s], control period dt [s], RK4 substeps per period."""

    horizon: float = 60.0
    control_dt: float = 0.01
    substeps: int = 10

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.control_dt))


@dataclasses.dataclass(frozen=True)
class SensitivitySection:
    """``[sensitivity]``: J = mean over the study's samples of ``metric``."""

    metric: str = "pos_rms"
    # Relative step of the central-difference check. Over 60 s some samples sit near a
    # bifurcation (paper study, backstepping, sample 25: dm/dk4 = 0.94 against a median of
    # ~1e-3), and their metric curves on a scale of ~1e-6 of the gain: the FD error of J on
    # samples 0..63 was 2e-1 at 1e-5, 2e-3 at 1e-6, 5e-5 at 1e-7, 1e-6 at 1e-8.
    fd_step: float = 1e-7
    fd_samples: int = 64  # samples 0..fd_samples-1 carry the FD check; 0 means all of them


@dataclasses.dataclass(frozen=True)
class TuningSection:
    """``[tuning]``: robust gain tuning, mean + cvar_weight CVaR_0.9 + effort_weight effort."""

    controller: str = ""  # a controller's name; "" means the last of [study] controllers
    metric: str = "pos_rms"
    steps: int = 40
    learning_rate: float = 0.05
    n_train: int = 64
    n_heldout: int = 256
    cvar_weight: float = 0.5
    effort_weight: float = 0.0


@dataclasses.dataclass(frozen=True)
class RequirementsSection:
    """``[requirements]``: the largest acceptable value of each named metric, and the
    statistics of the verdicts (docs/results-format.md, "/requirements").

    ``limits`` is ((metric, limit), ...) in the order of the study file, the scalar limits
    (sugar for ``always[0, T] (metric <= limit)``, margin rho = limit - metric); ``formulas``
    is ((name, formula), ...), the ``[requirements.<name>] formula`` tables (docs/model.md,
    "Requirements as formulas"). Both empty means the study has no requirements (and its
    results file no ``/requirements`` group).
    """

    limits: tuple[tuple[str, float], ...] = ()
    formulas: tuple[tuple[str, str], ...] = ()
    confidence: float = 0.95  # of every interval and certificate
    target_p_fail: float = 0.01  # the epsilon of "p_fail <= epsilon is certified"

    @property
    def names(self) -> tuple[str, ...]:
        """Every requirement's name: the limits' metrics, then the formulas'."""
        return tuple(k for k, _ in self.limits) + tuple(k for k, _ in self.formulas)


@dataclasses.dataclass(frozen=True)
class WorstCaseSection:
    """``[worst_case]``: the gradient worst-case search and the margin bisection
    (``ductjax worst-case``, ``ductjax margin``; docs/model.md, "Worst case and margins")."""

    sigma_box: float = 3.0  # a normal parameter's support is mean +- sigma_box std
    n_starts: int = 8  # ascent starts: the file's worst Monte Carlo samples, then random ones
    steps: int = 6  # projected Adam steps per start
    learning_rate: float = 0.1  # Adam step on box-normalised coordinates u in [0, 1]
    n_disturbances: int = 4  # R brush-disturbance draws shared by every candidate plant
    margin_starts: int = 3  # the cheaper search inside each bisection step of ``margin``
    margin_steps: int = 6


@dataclasses.dataclass(frozen=True)
class RareSection:
    """``[rare]``: subset simulation of P(fail) (``ductjax rare``; docs/model.md, "Rare
    failures")."""

    p0: float = 0.1  # conditional probability of a level; 1/p0 and n_per_level p0 integers
    n_per_level: int = 1000  # samples per level N
    max_levels: int = 10  # levels at most, the Monte Carlo level included
    seed: int = 0  # of the proposals and of level 0 (disturbances: fresh keys, see rare.py)
    spread: float = 1.0  # std dev of the component-wise proposal in standard-normal space
    key_redraw: float = 0.5  # probability that a chain move redraws the disturbance key
    curve_down_to: float = 1.0  # extra levels past the limit, for the P(fail) curve only


@dataclasses.dataclass(frozen=True)
class Uncertain:
    """One ``[uncertainty]`` entry: the parameter ``name`` and its distribution
    (:mod:`ductjax.model.distributions`; docs/model.md §8)."""

    name: str
    dist: Distribution

    def support(self) -> tuple[float, float]:
        """The closed range [lo, hi] of the values a draw can take."""
        return self.dist.support

    def describe(self) -> str:
        return self.dist.describe()


DEFAULT_UNCERTAINTY: tuple[Uncertain, ...] = (  # docs/model.md §6, in the canonical order
    Uncertain("arm_length", Uniform(0.15, 0.25)),
    Uncertain("mu_x", Uniform(0.05, 0.15)),
    Uncertain("mu_y", Uniform(0.3, 0.7)),
    Uncertain("arm_frequency", Uniform(0.1, 0.5)),
    Uncertain("arm_phase", Uniform(0.0, 2.0 * math.pi)),
    Uncertain("cm_offset", Uniform(-0.02, 0.02)),
    Uncertain("pressing_force", Uniform(10.0, 30.0)),
)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A fully resolved, validated study. Build it with :func:`load_study`."""

    study: StudySection = StudySection()
    time: TimeSection = TimeSection()
    reference_kind: str = "paper_sine"
    reference: Any = dataclasses.field(default_factory=lambda: PATHS["paper_sine"]())
    plant: PlantParams = PlantParams()
    sensor: SensorParams = SensorParams()
    gains: Gains = Gains()
    uncertainty: tuple[Uncertain, ...] = DEFAULT_UNCERTAINTY
    sensitivity: SensitivitySection = SensitivitySection()
    tuning: TuningSection = TuningSection()
    requirements: RequirementsSection = RequirementsSection()
    # The controllers' own gains, [gains.<controller name>]: ((controller, ((gain, value),
    # ...)), ...), every own gain of every controller of the study (a tuple: the config is
    # hashable). The shared gains k1 ... eta are ``gains``.
    controller_gains: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = ()
    worst_case: WorstCaseSection = WorstCaseSection()
    rare: RareSection = RareSection()

    @property
    def name(self) -> str:
        return self.study.name

    @property
    def n_trace(self) -> int:
        """Number of Monte Carlo samples whose full traces are kept."""
        return min(self.study.trace_samples, self.study.n_samples)

    def controllers(self) -> tuple[Controller, ...]:
        """The study's controllers, in ``[study] controllers`` order (the first is the baseline).

        Raises:
            StudyError: an entry names no controller (e.g. a results file read where its
                "module:attribute" controller cannot be imported).
        """
        return _resolve_all(self.study.controllers, self.study.controller_path)

    @property
    def controller_names(self) -> tuple[str, ...]:
        """The controllers' names: the groups of the results file, in study order."""
        return tuple(c.name for c in self.controllers())

    def controller(self, name: str | Controller) -> Controller:
        """The study's controller called ``name`` (a :class:`Controller` is returned as is)."""
        if isinstance(name, Controller):
            return name
        for c in self.controllers():
            if c.name == name:
                return c
        raise StudyError(
            f"no controller {name!r} in [study] controllers "
            f"(names: {', '.join(self.controller_names)})"
        )

    def gains_of(self, controller: str | Controller) -> GainSet:
        """The gains of one controller (Python floats, in the controller's order): a shared
        gain from ``[gains]``, an own gain from ``[gains.<name>]`` or the default."""
        c = self.controller(controller)
        own = dict(dict(self.controller_gains).get(c.name, ()))
        return GainSet(
            (k, float(getattr(self.gains, k)) if k in GAIN_NAMES else own.get(k, v))
            for k, v in c.gains.items()
        )

    def default_out(self) -> Path:
        if self.study.out:
            return Path(self.study.out)
        return Path("results") / self.name / f"{self.name}.h5"

    def to_toml(self) -> str:
        return to_toml(self)

    def fingerprint(self) -> str:
        """A hash of everything that changes results; chunk_size and out do not."""
        data = _as_dict(self)
        data["study"].pop("chunk_size")
        data["study"].pop("out")
        # stop_when decides how many of the same samples run, and n_samples caps them: a
        # study resumes, with the same chunks, whatever its criterion says
        data["study"].pop("stop_when", None)
        # The verdicts are computed from the metrics, which the limits do not change: a study
        # resumes, and ``verify`` accepts its file, whatever its [requirements] say.
        data.pop("requirements", None)
        # A formula's robustness is computed inside the simulation and kept per chunk, so
        # the formulas (only they) are part of what a chunk holds.
        if self.requirements.formulas:
            data["requirement_formulas"] = [list(f) for f in self.requirements.formulas]
        data["study"].pop("controller_path", None)  # where the code is, not what it computes
        # The sections that only steer one analysis command (each records its settings in its
        # own group): no sample of the study changes, so every command accepts the file.
        for section in ("sensitivity", "tuning", "worst_case", "rare"):
            data.pop(section, None)
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]

    def monitors(self) -> tuple[Monitor, ...]:
        """The compiled ``[requirements.<name>] formula`` of each formula requirement, in
        order (:func:`ductjax.model.stl.compile` at the study's control period and horizon)."""
        return _monitors(self)


# ----------------------------------------------------------------------------------------
# Parsing


def _type_name(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        type(v), f"a {type(v).__name__}"
    )


def _check_type(where: str, value: Any, want: Any, allow_inf: bool = False) -> Any:
    """``value`` as type ``want`` (float, int, bool, str, tuple[str, ...] or
    tuple[float, ...]); ``allow_inf`` lets a float be +inf."""
    if want is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StudyError(f"{where}: expected a number, got {_type_name(value)} {value!r}")
        value = float(value)
        if not math.isfinite(value) and not (allow_inf and value == math.inf):
            raise StudyError(f"{where}: must be finite, got {value!r}")
        return value
    if want is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise StudyError(f"{where}: expected an integer, got {_type_name(value)} {value!r}")
        return value
    if want is bool:
        if not isinstance(value, bool):
            raise StudyError(f"{where}: expected true or false, got {_type_name(value)} {value!r}")
        return value
    if want is str:
        if not isinstance(value, str):
            raise StudyError(f"{where}: expected a string, got {_type_name(value)} {value!r}")
        return value
    if want == tuple[str, ...]:
        if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
            raise StudyError(f"{where}: expected a list of strings, got {value!r}")
        return tuple(value)
    if want == tuple[float, ...]:
        if not isinstance(value, list) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
        ):
            raise StudyError(f"{where}: expected a list of numbers, got {value!r}")
        return tuple(_check_type(where, x, float) for x in value)
    raise TypeError(want)  # pragma: no cover


def _field_types(cls: type) -> dict[str, Any]:
    """Field name -> Python type, from the defaults (all fields here have one)."""
    out = {}
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, tuple):  # a list key: its default's items give the item type
            numbers = default and all(isinstance(x, float) for x in default)
            out[f.name] = tuple[float, ...] if numbers else tuple[str, ...]
        else:
            out[f.name] = type(default)
    return out


def _parse_section(
    section: str,
    table: Any,
    cls: type,
    keys: tuple[str, ...] | None = None,
    inf_ok: frozenset[str] = frozenset(),
):
    """Validated keyword arguments for ``cls`` from one TOML table: the keys and types
    (``inf_ok``: the float keys where +inf is valid); a study parameter's bound is
    :func:`_parse_params`'s."""
    if not isinstance(table, dict):
        raise StudyError(f"[{section}]: expected a table, got {_type_name(table)}")
    types = _field_types(cls)
    allowed = keys if keys is not None else tuple(types)
    out = {}
    for key, value in table.items():
        if key not in allowed:
            raise StudyError(
                f"[{section}] {key}: unknown key ({did_you_mean(key, allowed)}"
                f"allowed: {', '.join(allowed)})"
            )
        out[key] = _check_type(f"[{section}] {key}", value, types[key], key in inf_ok)
    return out


def _parse_params(cls: type, **tables: Any) -> dict[str, Any]:
    """Validated keyword arguments for ``cls`` (PlantParams, SensorParams, Gains) from the
    TOML tables of its sections, every key's type first, then its bound (PARAMETERS)."""
    out = {}
    for section, table in tables.items():
        keys = section_keys(section)
        inf_ok = frozenset(k for k in keys if PARAMETERS[k].inf_ok)
        out.update(_parse_section(section, table, cls, keys, inf_ok))
    for key, value in out.items():
        p = PARAMETERS[key]
        if p.bound is not None:  # every number; load_transfer is a bool
            _check_bound(f"[{p.section}] {key}", value, p.bound)
    return out


def _check_bound(where: str, value: float, bound: str) -> None:
    if not satisfies(value, bound):
        raise StudyError(f"{where}: must be {bound}, got {value!r}")


def _parse_uncertainty(table: Any) -> tuple[Uncertain, ...]:
    """The ``[uncertainty]`` entries, in canonical order; the support of each distribution is
    checked against its parameter's bounds by :func:`_check_supports`."""
    if not isinstance(table, dict):
        raise StudyError(f"[uncertainty]: expected a table, got {_type_name(table)}")
    forms = " or ".join(f"{{ {d} = {c.form} }}" for d, c in DISTRIBUTIONS.items())
    out = []
    for key, spec in table.items():
        where = f"[uncertainty] {key}"
        if key not in STREAM_ORDER:
            raise StudyError(
                f"{where}: unknown parameter ({did_you_mean(key, STREAM_ORDER)}"
                f"allowed: {', '.join(STREAM_ORDER)})"
            )
        if not isinstance(spec, dict) or len(spec) != 1:
            raise StudyError(f"{where}: expected {forms}")
        ((dist, numbers),) = spec.items()
        if dist not in DISTRIBUTIONS:
            raise StudyError(
                f"{where}: unknown distribution {dist!r} ({did_you_mean(dist, DISTRIBUTIONS)}"
                f"use {', '.join(DISTRIBUTIONS)})"
            )
        cls = DISTRIBUTIONS[dist]
        if not isinstance(numbers, list) or len(numbers) != cls.form.count(",") + 1:
            raise StudyError(f"{where}: {dist} expects {cls.form}, got {numbers!r}")
        x = [_check_type(f"{where}.{dist}", v, float) for v in numbers]
        try:
            out.append(Uncertain(key, cls(*x)))
        except ValueError as exc:  # the distribution's own check of its numbers
            raise StudyError(f"{where}: {exc}") from None
    return tuple(sorted(out, key=lambda u: STREAM_ORDER.index(u.name)))


def _check_supports(uncertainty: tuple[Uncertain, ...], plant: PlantParams) -> None:
    """Every value a distribution can draw must satisfy its parameter's bound, not only the
    nominal value (docs/model.md §9): a normal has unbounded support, so it is refused on a
    bounded parameter; |cm_offset| stays below half of the smallest track drawn."""
    support = {u.name: u.support() for u in uncertainty}
    for u in uncertainty:
        try:
            u.dist.check_bound(u.name, PARAMETERS[u.name].bound)
        except ValueError as exc:
            raise StudyError(f"[uncertainty] {u.name}: {u.describe()} {exc}") from None
    if "cm_offset" in support or "track" in support:
        lo, hi = support.get("cm_offset", (plant.cm_offset, plant.cm_offset))
        half = 0.5 * support.get("track", (plant.track, plant.track))[0]
        if not max(-lo, hi) < half:
            drawn = [u.describe() for u in uncertainty if u.name in ("cm_offset", "track")]
            raise StudyError(
                f"[uncertainty] cm_offset: with {' and '.join(drawn)}, |cm_offset| can reach "
                f"{max(-lo, hi)!r} m, not below half the smallest track ({half!r} m)"
            )


def _read_toml(path: Path) -> dict[str, Any]:
    """The table of a study file; a file that cannot be read or is not UTF-8 TOML is a
    :class:`StudyError`. A UTF-8 byte order mark at the head is allowed (some editors write
    one)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise StudyError(f"{path}: no such study file") from None
    except IsADirectoryError:
        raise StudyError(f"{path}: is a directory, not a study file") from None
    except OSError as exc:
        raise StudyError(f"{path}: cannot read the study file ({exc.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise StudyError(
            f"{path}: not a UTF-8 text file (byte {exc.start} is {data[exc.start]:#04x})"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{path}: not valid TOML ({exc})") from None


_SECTIONS = (
    "study",
    "time",
    "reference",
    "platform",
    "brush",
    "sensor",
    "gains",
    "uncertainty",
    "sensitivity",
    "tuning",
    "requirements",
    "worst_case",
    "rare",
)


def load_study(
    source: str | os.PathLike | Mapping[str, Any],
    *,
    import_controllers: bool = True,
    overrides: Any = (),
) -> StudyConfig:
    """Parse and validate a study.

    Args:
        source: a path to a TOML study file, or the same content as a dict.
        import_controllers: import the "module:attribute" controllers and check their gains.
            False (for a results file's stored config) accepts them unchecked, so that a file
            opens for its metrics where their module is absent.
        overrides: ``"SECTION.KEY=VALUE"`` changes (the command line's ``--set``) applied to
            the parsed table before it is validated (:func:`apply_overrides`); a
            :class:`StudyPath` source brings its own.

    Returns:
        The resolved :class:`StudyConfig`.

    Raises:
        StudyError: with a one-line message naming the offending key.
    """
    default_name = "study"
    folder = Path.cwd()
    if isinstance(source, Mapping):
        raw = dict(source)
    else:
        path = Path(source)
        default_name = path.stem
        folder = path.resolve().parent
        raw = _read_toml(path)
    overrides = tuple(overrides) or getattr(source, "overrides", ())
    if overrides:
        raw = apply_overrides(raw, overrides)
        try:
            return _load(raw, default_name, folder, import_controllers)
        except StudyError as exc:  # name the --set entry whose key the message names
            for item in overrides:
                *sections, key = item.partition("=")[0].strip().split(".")
                if str(exc).startswith((f"[{'.'.join(sections)}] {key}", f"[{sections[0]}]:")):
                    raise StudyError(f"--set {item}: {exc}") from None
            raise
    return _load(raw, default_name, folder, import_controllers)


def _load(
    raw: dict[str, Any], default_name: str, folder: Path, import_controllers: bool
) -> StudyConfig:
    """:func:`load_study` of the parsed table ``raw``."""
    for section in raw:
        if section not in _SECTIONS:
            raise StudyError(
                f"[{section}]: unknown section ({did_you_mean(section, _SECTIONS)}"
                f"allowed: {', '.join(_SECTIONS)})"
            )

    study_table = raw.get("study", {})
    stop_table = None
    if isinstance(study_table, dict) and "stop_when" in study_table:
        study_table = dict(study_table)
        stop_table = study_table.pop("stop_when")
    study_kw = _parse_section("study", study_table, StudySection)
    study_kw.setdefault("name", default_name)
    if any(is_external(c) for c in study_kw.get("controllers", ())) or study_kw.get(
        "controller_path"
    ):
        study_kw["controller_path"] = str(folder / study_kw.get("controller_path", ""))
    study = StudySection(**study_kw)
    _validate_study(study)
    resolved = import_controllers or not any(map(is_external, study.controllers))
    ctrls = _resolve_all(study.controllers, study.controller_path) if resolved else None

    time = TimeSection(**_parse_section("time", raw.get("time", {}), TimeSection))
    _validate_time(time)

    ref_table = raw.get("reference", {})
    if not isinstance(ref_table, dict):
        raise StudyError(f"[reference]: expected a table, got {_type_name(ref_table)}")
    ref_table = dict(ref_table)
    kind = ref_table.pop("kind", "paper_sine")
    if not isinstance(kind, str) or kind not in PATHS:
        raise StudyError(
            f"[reference] kind: unknown path {kind!r} ({did_you_mean(kind, PATHS)}"
            f"allowed: {', '.join(PATHS)})"
        )
    path_cls = PATHS[kind]
    ref_kw = _parse_section("reference", ref_table, path_cls)
    reference = path_cls(**ref_kw)
    validate = getattr(reference, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            raise StudyError(f"[reference] {exc}") from None

    plant = PlantParams(
        **_parse_params(PlantParams, platform=raw.get("platform", {}), brush=raw.get("brush", {}))
    )
    if abs(plant.cm_offset) >= 0.5 * plant.track:
        raise StudyError(
            f"[brush] cm_offset: |{plant.cm_offset!r}| must be below half the track "
            f"({0.5 * plant.track!r} m)"
        )

    sensor = SensorParams(**_parse_params(SensorParams, sensor=raw.get("sensor", {})))

    gains_table = raw.get("gains", {})
    own_tables = {}
    if isinstance(gains_table, dict):
        own_tables = {k: v for k, v in gains_table.items() if isinstance(v, dict)}
        gains_table = {k: v for k, v in gains_table.items() if k not in own_tables}
    gains = Gains(**_parse_params(Gains, gains=gains_table))

    uncertainty = (
        _parse_uncertainty(raw["uncertainty"]) if "uncertainty" in raw else DEFAULT_UNCERTAINTY
    )
    _check_supports(uncertainty, plant)

    sens = SensitivitySection(
        **_parse_section("sensitivity", raw.get("sensitivity", {}), SensitivitySection)
    )
    _check_metric("[sensitivity] metric", sens.metric)
    _check_bound("[sensitivity] fd_step", sens.fd_step, POSITIVE)
    if sens.fd_samples < 0:
        raise StudyError(f"[sensitivity] fd_samples: must be >= 0, got {sens.fd_samples!r}")

    controller_gains = _parse_own_gains(own_tables, ctrls)
    tuning_kw = _parse_section("tuning", raw.get("tuning", {}), TuningSection)
    if not tuning_kw.get("controller") and ctrls is not None:
        tuning_kw["controller"] = ctrls[-1].name
    tuning = TuningSection(**tuning_kw)
    _validate_tuning(tuning, ctrls)

    requirements = (
        _parse_requirements(raw["requirements"]) if "requirements" in raw else RequirementsSection()
    )

    worst_case = WorstCaseSection(
        **_parse_section("worst_case", raw.get("worst_case", {}), WorstCaseSection)
    )
    _validate_worst_case(worst_case)
    rare = RareSection(**_parse_section("rare", raw.get("rare", {}), RareSection))
    _validate_rare(rare)

    if stop_table is not None:
        study = dataclasses.replace(study, stop_when=_parse_stop_when(stop_table, requirements))

    config = StudyConfig(
        study=study,
        time=time,
        reference_kind=kind,
        reference=reference,
        plant=plant,
        sensor=sensor,
        gains=gains,
        uncertainty=uncertainty,
        sensitivity=sens,
        tuning=tuning,
        requirements=requirements,
        controller_gains=controller_gains,
        worst_case=worst_case,
        rare=rare,
    )
    if ctrls is not None:
        _check_signatures(config, ctrls)
    if requirements.formulas:
        _check_formulas(config)
    return config


#: A formula requirement's name: it names an HDF5 group and a ``--requirement``.
_REQUIREMENT_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _parse_requirements(table: Any) -> RequirementsSection:
    """``[requirements]``: metric = limit (> 0, finite), ``[requirements.<name>] formula =
    "..."`` (checked against the study in :func:`_check_formulas`), confidence and
    target_p_fail in (0, 1). A table must name at least one requirement."""
    if not isinstance(table, dict):
        raise StudyError(f"[requirements]: expected a table, got {_type_name(table)}")
    limits, formulas, kw = [], [], {}
    for key, value in table.items():
        where = f"[requirements] {key}"
        if key in ("confidence", "target_p_fail"):
            v = _check_type(where, value, float)
            if not 0.0 < v < 1.0:
                raise StudyError(f"{where}: must be in (0, 1), got {v!r}")
            kw[key] = v
        elif key in metric_names(kind=VALUE):
            v = _check_type(where, value, float)
            _check_bound(where, v, POSITIVE)
            limits.append((key, v))
        elif isinstance(value, dict):
            where = f"[requirements.{key}]"
            if not _REQUIREMENT_NAME.fullmatch(key) or key == "all":
                raise StudyError(
                    f"{where}: a requirement's name must be a word of letters, digits and _ "
                    f"(not starting with a digit), and not 'all'"
                )
            if set(value) != {"formula"}:
                raise StudyError(
                    f'{where}: expected exactly one key, formula = "...", got keys {sorted(value)}'
                )
            formulas.append((key, _check_type(f"{where} formula", value["formula"], str)))
        else:
            allowed = ", ".join(metric_names(kind=VALUE))
            raise StudyError(
                f"{where}: unknown key (allowed: a metric, {allowed}; "
                f"a table [requirements.<name>] with a formula; or confidence, target_p_fail)"
            )
    if not limits and not formulas:
        raise StudyError(
            "[requirements]: names no requirement (e.g. pos_max = 0.05, or "
            '[requirements.<name>] formula = "always[0, T] (e_pos <= 0.05)")'
        )
    section = RequirementsSection(limits=tuple(limits), formulas=tuple(formulas), **kw)
    _check_zero_fail_size(section.confidence, section.target_p_fail)
    return section


@functools.lru_cache(maxsize=32)
def _monitors(config: StudyConfig) -> tuple[Monitor, ...]:
    """Compile every formula of ``config`` (raises :class:`ductjax.model.stl.FormulaError`)."""
    # lazily: lark is imported only by a study that has formulas
    from ductjax.model.signals import available as available_signals
    from ductjax.model.stl import compile as stl_compile

    known = available_signals(config.reference, config.plant.tau_max)
    dt, n = config.time.control_dt, config.time.n_steps
    return tuple(
        stl_compile(text, dt, n, signals_known=known, name=name)
        for name, text in config.requirements.formulas
    )


def _check_formulas(config: StudyConfig) -> None:
    """Refuse, before anything runs, a formula that does not parse or fit the study (one
    line: the requirement, the column, what was expected)."""
    from ductjax.model.stl import FormulaError

    try:
        _monitors(config)
    except FormulaError as exc:
        raise StudyError(str(exc)) from None


#: The largest zero-failure sample size a verdict can hold: ``n_zero_fail`` is an int64
#: attribute of ``/requirements`` (docs/results-format.md).
MAX_ZERO_FAIL = 2**63 - 1


def _check_zero_fail_size(confidence: float, eps: float) -> None:
    """Refuse a target_p_fail so small that the zero-failure sample size
    ceil(ln(1 - confidence) / ln(1 - eps)) of its verdicts does not fit an int64 (below about
    3.2e-19 at confidence 0.95; an infinite size, from eps = 5e-324, cannot be rounded)."""
    n = math.log1p(-confidence) / math.log1p(-eps)
    if not n < 2.0**63:  # the float whose ceiling fits: every float < 2^63 is at most 2^63 - 1
        bound = -math.log1p(-confidence) / 2.0**63  # to first order in eps
        digit = 10.0 ** (math.floor(math.log10(bound)) - 2)
        smallest = math.ceil(bound * (1 + 1e-9) / digit) * digit  # 3 digits, rounded up
        raise StudyError(
            f"[requirements] target_p_fail: {eps!r} would need {n:.3g} samples with no "
            f"failure to certify at confidence {confidence!r}, more than an int64 holds "
            f"(2^63 - 1); use a target_p_fail of at least {smallest:.3g}"
        )


def _resolve_all(entries: tuple[str, ...], folder: str) -> tuple[Controller, ...]:
    """The controllers of ``[study] controllers``, their names checked distinct."""
    out = []
    for entry in entries:
        try:
            out.append(resolve(entry, folder or None))
        except ControllerNotFound as exc:
            raise StudyError(f"[study] controllers: {exc}") from None
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise StudyError(f"[study] controllers: duplicate controller names in {names!r}")
    return tuple(out)


def _check_signatures(config: StudyConfig, ctrls: tuple[Controller, ...]) -> None:
    """Trace each "module:attribute" controller's init and one step abstractly with the
    study's parameters (milliseconds), so that a wrong torque shape, return arity or cstate
    is one line before anything runs or is written. The built-ins are checked by the tests.
    The parameters are abstract (the shapes and the study dtype of ``controller_params``'s):
    the trace sees tracers either way, and no array is made."""
    if not any(map(is_external, config.study.controllers)):
        return  # JAX is not imported for the built-ins (ductjax.base.lazyjax)
    import jax
    import numpy as np

    dtype = np.float32 if config.study.dtype == "float32" else np.float64
    for entry, c in zip(config.study.controllers, ctrls):
        if is_external(entry):
            params = jax.tree_util.tree_map(
                lambda x: jax.ShapeDtypeStruct(np.shape(x), dtype),
                ControllerParams(config.gains_of(c), config.plant, config.time.control_dt),
            )
            try:
                check_signature(c, params, entry)
            except ControllerSignatureError as exc:
                raise StudyError(f"[study] controllers: {exc}") from None


def _parse_own_gains(
    tables: Mapping[str, Any], ctrls: tuple[Controller, ...] | None
) -> tuple[tuple[str, tuple[tuple[str, float], ...]], ...]:
    """Every own gain of every controller, from the ``[gains.<controller name>]`` tables and
    the controllers' defaults. ``ctrls`` None (not imported): the tables as they are."""
    by_name = {c.name: c for c in ctrls} if ctrls is not None else None
    values: dict[str, dict[str, float]] = {}
    for name, table in tables.items():
        where = f"[gains.{name}]"
        if by_name is not None and name not in by_name:
            raise StudyError(
                f"{where}: no controller {name!r} in [study] controllers "
                f"(names: {', '.join(by_name)})"
            )
        own = (
            () if by_name is None else tuple(k for k in by_name[name].gains if k not in GAIN_NAMES)
        )
        values[name] = {}
        for key, value in table.items():
            if by_name is not None and key not in own:
                if key in GAIN_NAMES:
                    raise StudyError(f"{where} {key}: a shared gain; set it in [gains]")
                raise StudyError(
                    f"{where} {key}: unknown gain (own gains of {name}: {', '.join(own) or 'none'})"
                )
            values[name][key] = _check_type(f"{where} {key}", value, float)
    if by_name is not None:
        for c in ctrls:
            own = {k: v for k, v in c.gains.items() if k not in GAIN_NAMES}
            if own:
                values[c.name] = own | values.get(c.name, {})
        values = {c.name: values[c.name] for c in ctrls if c.name in values}  # study order
    return tuple((c, tuple(g.items())) for c, g in values.items())


def _parse_stop_when(table: Any, req: RequirementsSection) -> StopWhen:
    """``{ metric = M, ci_halfwidth = H }`` or ``{ requirement = R, p_fail_upper = P }``."""
    where = "[study] stop_when"
    forms = (
        '{ metric = "pos_rms", ci_halfwidth = 0.001 } or '
        '{ requirement = "pos_max", p_fail_upper = 0.01 }'
    )
    if not isinstance(table, dict):
        raise StudyError(f"{where}: expected {forms}, got {_type_name(table)}")
    if set(table) == {"metric", "ci_halfwidth"}:
        name = _check_type(f"{where}.metric", table["metric"], str)
        _check_metric(f"{where}.metric", name)
        h = _check_type(f"{where}.ci_halfwidth", table["ci_halfwidth"], float)
        _check_bound(f"{where}.ci_halfwidth", h, POSITIVE)
        return StopWhen("ci_halfwidth", name, h)
    if set(table) == {"requirement", "p_fail_upper"}:
        name = _check_type(f"{where}.requirement", table["requirement"], str)
        names = [*req.names, "all"]
        if not req.names:
            raise StudyError(f"{where}.requirement: the study has no [requirements] table")
        if name not in names:
            raise StudyError(
                f"{where}.requirement: {name!r} is not in [requirements] "
                f"(allowed: {', '.join(names)})"
            )
        p = _check_type(f"{where}.p_fail_upper", table["p_fail_upper"], float)
        if not 0.0 < p < 1.0:
            raise StudyError(f"{where}.p_fail_upper: must be in (0, 1), got {p!r}")
        return StopWhen("p_fail_upper", name, p)
    raise StudyError(f"{where}: expected {forms}, got keys {sorted(table)}")


def _check_metric(where: str, metric: str) -> None:
    allowed = metric_names(kind=VALUE)
    if metric not in allowed:
        raise StudyError(
            f"{where}: unknown metric {metric!r} ({did_you_mean(metric, allowed)}"
            f"allowed: {', '.join(allowed)})"
        )


#: Longest study name, in UTF-8 bytes: it becomes a file name (``<name>.h5``, and beside it
#: ``<name>.h5.partial`` and ``<name>.h5.tmp-<pid>``), which most file systems cap at 255.
MAX_NAME_BYTES = 200
#: Sample indices are uint32 (``fold_in``) and 2^32 - 1 is the nominal run's (docs/model.md §8).
MAX_SAMPLES = 2**32 - 1


def _validate_study(s: StudySection) -> None:
    if not s.name or any(c in s.name for c in "/\\") or s.name.startswith("."):
        raise StudyError(f"[study] name: must be a plain file name, got {s.name!r}")
    if not s.name.isprintable():
        raise StudyError(f"[study] name: must not hold control characters, got {s.name!r}")
    if len(s.name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        raise StudyError(
            f"[study] name: at most {MAX_NAME_BYTES} bytes (it names files), got "
            f"{len(s.name.encode('utf-8', 'surrogatepass'))}"
        )
    if "\0" in s.out:
        raise StudyError(f"[study] out: must not hold a NUL character, got {s.out!r}")
    if not 0 <= s.seed < 2**32:
        raise StudyError(f"[study] seed: must be in [0, 2^32), got {s.seed!r}")
    if s.n_samples < 1:
        raise StudyError(f"[study] n_samples: must be >= 1, got {s.n_samples!r}")
    if s.n_samples > MAX_SAMPLES:
        raise StudyError(
            f"[study] n_samples: at most 2^32 - 1 = {MAX_SAMPLES} (sample indices are 32-bit and "
            f"2^32 - 1 is the nominal run's), got {s.n_samples!r}"
        )
    if not s.controllers:
        raise StudyError("[study] controllers: must name at least one controller")
    if len(set(s.controllers)) != len(s.controllers):
        raise StudyError(f"[study] controllers: duplicate names in {list(s.controllers)!r}")
    if s.chunk_size < 1:
        raise StudyError(f"[study] chunk_size: must be >= 1, got {s.chunk_size!r}")
    if s.trace_samples < 0:
        raise StudyError(f"[study] trace_samples: must be >= 0, got {s.trace_samples!r}")
    if s.trace_every < 1:
        raise StudyError(f"[study] trace_every: must be >= 1, got {s.trace_every!r}")
    if s.sampling not in ("random", "sobol"):
        raise StudyError(f'[study] sampling: must be "random" or "sobol", got {s.sampling!r}')
    if s.qmc_replicates < 2:
        raise StudyError(f"[study] qmc_replicates: must be >= 2, got {s.qmc_replicates!r}")
    if s.dtype not in ("float64", "float32"):
        raise StudyError(f'[study] dtype: must be "float64" or "float32", got {s.dtype!r}')


#: Fewest control periods N of a horizon: the steady-state window of pos_ss is k >= 2N/3.
MIN_STEPS = 3


def _validate_time(t: TimeSection) -> None:
    _check_bound("[time] horizon", t.horizon, POSITIVE)
    _check_bound("[time] control_dt", t.control_dt, POSITIVE)
    if t.substeps < 1:
        raise StudyError(f"[time] substeps: must be >= 1, got {t.substeps!r}")
    ratio = t.horizon / t.control_dt
    if not math.isfinite(ratio):
        raise StudyError(
            f"[time] control_dt: {t.control_dt!r} s makes horizon / control_dt = {ratio!r} "
            f"control periods"
        )
    if t.n_steps < 1 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
        raise StudyError(
            f"[time] horizon: must be a whole number of control periods "
            f"({t.horizon!r} / {t.control_dt!r} = {ratio!r})"
        )
    if t.n_steps < MIN_STEPS:
        # pos_ss averages t_k >= 2T/3, empty below N = 3 (docs/model.md §7).
        raise StudyError(
            f"[time] horizon: at least {MIN_STEPS} control periods ({MIN_STEPS * t.control_dt!r}"
            f" s), so that the steady-state window t >= 2T/3 holds a sample; got {t.n_steps}"
        )


def _validate_rare(r: RareSection) -> None:
    if not 0.0 < r.p0 < 1.0 or abs(1.0 / r.p0 - round(1.0 / r.p0)) > 1e-9:
        raise StudyError(f"[rare] p0: must be 1/k for an integer k >= 2, got {r.p0!r}")
    nc = r.n_per_level * r.p0
    if r.n_per_level < 2 or abs(nc - round(nc)) > 1e-9 or round(nc) < 1:
        raise StudyError(
            f"[rare] n_per_level: must be a multiple of 1/p0 = {round(1.0 / r.p0)}, got "
            f"{r.n_per_level!r}"
        )
    if r.max_levels < 1:
        raise StudyError(f"[rare] max_levels: must be >= 1, got {r.max_levels!r}")
    if not 0 <= r.seed < 2**32:
        raise StudyError(f"[rare] seed: must be in [0, 2^32), got {r.seed!r}")
    _check_bound("[rare] spread", r.spread, POSITIVE)
    if not 0.0 <= r.key_redraw <= 1.0:
        raise StudyError(f"[rare] key_redraw: must be in [0, 1], got {r.key_redraw!r}")
    if not 0.0 < r.curve_down_to <= 1.0:
        raise StudyError(f"[rare] curve_down_to: must be in (0, 1], got {r.curve_down_to!r}")


def _validate_tuning(t: TuningSection, ctrls: tuple[Controller, ...] | None) -> None:
    names = [c.name for c in ctrls] if ctrls is not None else None
    if names is not None and t.controller not in names:
        raise StudyError(
            f"[tuning] controller: {t.controller!r} is not in [study] controllers "
            f"(names: {', '.join(names)})"
        )
    _check_metric("[tuning] metric", t.metric)
    for key in ("steps", "n_train", "n_heldout"):
        if getattr(t, key) < 1:
            raise StudyError(f"[tuning] {key}: must be >= 1, got {getattr(t, key)!r}")
    if t.n_train + t.n_heldout > MAX_SAMPLES:  # samples 0 .. n_train + n_heldout - 1
        raise StudyError(
            f"[tuning] n_train + n_heldout: at most 2^32 - 1 = {MAX_SAMPLES} (sample indices "
            f"are 32-bit and 2^32 - 1 is the nominal run's), got {t.n_train + t.n_heldout!r}"
        )
    _check_bound("[tuning] learning_rate", t.learning_rate, POSITIVE)
    _check_bound("[tuning] cvar_weight", t.cvar_weight, NONNEG)
    _check_bound("[tuning] effort_weight", t.effort_weight, NONNEG)


#: The widest normal support box of the worst-case search [std devs]. No float64 draw lands
#: beyond ~8.2 std: 1 - Phi(8.3) is below float64's resolution of the CDF near 1, so the
#: inverse CDF of a uniform in (0, 1) never gets there. A wider box searches plants the study
#: cannot draw, and a huge one has infinite edges (sigma_box = 1e308: arm_phase = inf).
SIGMA_BOX_MAX = 8.0


def _validate_worst_case(w: WorstCaseSection) -> None:
    _check_bound("[worst_case] sigma_box", w.sigma_box, POSITIVE)
    if w.sigma_box > SIGMA_BOX_MAX:
        raise StudyError(
            f"[worst_case] sigma_box: must be <= {SIGMA_BOX_MAX:g} std devs (a normal's tail "
            f"beyond ~8.2 std is below float64's resolution of its CDF: no draw lands there), "
            f"got {w.sigma_box!r}"
        )
    _check_bound("[worst_case] learning_rate", w.learning_rate, POSITIVE)
    for key in ("n_starts", "steps", "n_disturbances", "margin_starts", "margin_steps"):
        if getattr(w, key) < 1:
            raise StudyError(f"[worst_case] {key}: must be >= 1, got {getattr(w, key)!r}")


# ----------------------------------------------------------------------------------------
# Writing the resolved study back as TOML (the results file's ``config`` attribute)


def _as_dict(cfg: StudyConfig) -> dict[str, dict[str, Any]]:
    plant = dataclasses.asdict(cfg.plant)
    own = {c: dict(g) for c, g in cfg.controller_gains}
    return (
        {
            "study": _study_dict(cfg.study),
            "time": dataclasses.asdict(cfg.time),
            "reference": {"kind": cfg.reference_kind} | _reference_dict(cfg.reference),
            "platform": {k: plant[k] for k in section_keys("platform")},
            "brush": {k: plant[k] for k in section_keys("brush")},
            "sensor": dataclasses.asdict(cfg.sensor),
            "gains": dataclasses.asdict(cfg.gains) | own,  # own gains: [gains.<controller>]
            "uncertainty": {u.name: u.dist.toml() for u in cfg.uncertainty},
            "sensitivity": dataclasses.asdict(cfg.sensitivity),
            "tuning": dataclasses.asdict(cfg.tuning),
            "worst_case": dataclasses.asdict(cfg.worst_case),
        }
        | _requirements_dict(cfg.requirements)
        | _rare_dict(cfg.rare)
    )


def _study_dict(s: StudySection) -> dict[str, Any]:
    """[study], with stop_when only where it is set (so that every other study's resolved
    config stays as it was)."""
    # the sampling keys only where they are not the defaults: every other study's resolved
    # config, and so its fingerprint, stays as it was
    quiet = {"stop_when"} | ({"sampling", "qmc_replicates"} if s.sampling == "random" else set())
    d = {f.name: getattr(s, f.name) for f in dataclasses.fields(s) if f.name not in quiet}
    d["controllers"] = list(s.controllers)
    if not d["controller_path"]:
        del d["controller_path"]  # only "module:attribute" entries need one
    if s.stop_when is not None:
        d["stop_when"] = s.stop_when.as_table()
    return d


def _rare_dict(r: RareSection) -> dict[str, dict[str, Any]]:
    """The [rare] table, or nothing when it is all defaults (so that the resolved config of
    every other study stays as it was)."""
    return {} if r == RareSection() else {"rare": dataclasses.asdict(r)}


def _requirements_dict(r: RequirementsSection) -> dict[str, dict[str, Any]]:
    """The [requirements] table, or nothing for a study without one (so that its resolved
    config, and every results file of it, stays as it was before requirements existed)."""
    if not r.names:
        return {}
    table = dict(r.limits) | {"confidence": r.confidence, "target_p_fail": r.target_p_fail}
    table |= {name: {"formula": text} for name, text in r.formulas}
    return {"requirements": table}


def _reference_dict(path: Any) -> dict[str, Any]:
    """[reference]'s keys, with duct_width only where it is set (so that the resolved config
    of every other study stays as it was)."""
    d = _plain(dataclasses.asdict(path))
    if d.get("duct_width") == 0.0:
        del d["duct_width"]
    return d


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(c in r for c in ".eE") else r + ".0"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))  # pragma: no cover


def to_toml(cfg: StudyConfig) -> str:
    """The fully resolved study as TOML text; ``load_study`` of it gives ``cfg`` back."""
    lines: list[str] = []
    for section, table in _as_dict(cfg).items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in table.items())
        lines.append("")
    return "\n".join(lines)


def study_from_toml_text(text: str, import_controllers: bool = False) -> StudyConfig:
    """Rebuild a config from the ``config`` attribute of a results file (see
    :func:`load_study` for ``import_controllers``)."""
    try:
        return load_study(tomllib.loads(text), import_controllers=import_controllers)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"stored config is not valid TOML ({exc})") from None
