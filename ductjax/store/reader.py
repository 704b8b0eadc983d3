"""Reading a results file: :func:`open_results` gives a :class:`Results` (numpy arrays and
the study), checked whole; :meth:`Results.to_pandas` and :meth:`Results.to_xarray` give the
Monte Carlo samples as tables (docs/analysis.md); the small readers (:func:`read_config`,
:func:`existing_config`, :func:`is_finished`, :func:`has_metrics`) that the writing
commands check before they compute."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from ductjax.model.config import StudyConfig, StudyError, study_from_toml_text
from ductjax.model.metrics import VALUE
from ductjax.model.metrics import names as metric_names
from ductjax.model.metrics import units as metric_units
from ductjax.model.params import PARAMETERS
from ductjax.model.rollout import SIGNAL_NAMES
from ductjax.store.schema import READABLE_SCHEMAS, ResultsError
from ductjax.store.tree import plain_attrs as _attrs
from ductjax.store.tree import read_tree as _tree

if TYPE_CHECKING:  # the "analysis" extra, imported only by the methods that need it
    import pandas
    import xarray


@dataclasses.dataclass
class Results:
    """A results file in memory; arrays are numpy.

    Attributes:
        path: where it was read from.
        config: the study it was computed from.
        attrs: the root attributes.
        nominal: controller -> {"metrics": {name: float}, "signals": {name: [K]}}.
        samples: parameter -> [n_samples].
        metrics: controller -> metric -> [n_samples].
        traces: controller -> signal -> [trace_samples, K].
        errors: controller -> e_pos [n_samples, K] (float32).
        summary: controller -> metric -> {mean, std, p05, p50, p95, ci95_lo, ci95_hi, n_ok}.
        paired: controller -> metric -> {mean, ci95_lo, ci95_hi, win_rate, n_ok}, of
            baseline − controller for every controller but the baseline (the first).
        extra: any other top-level group, as nested dicts of arrays and attributes
            (``/sensitivity``, ``/tuning``, ``/gsa``, ...).
        requirements: the ``/requirements`` group (docs/results-format.md) as a nested dict:
            {"attrs": {...}, controller: {requirement: {"attrs": {...}, "worst_samples": ...}},
            "paired": {...}}; empty without the group.
    """

    path: Path
    config: StudyConfig
    attrs: dict[str, Any]
    nominal: dict[str, dict[str, dict[str, Any]]]
    samples: dict[str, np.ndarray]
    metrics: dict[str, dict[str, np.ndarray]]
    traces: dict[str, dict[str, np.ndarray]]
    errors: dict[str, np.ndarray]
    summary: dict[str, dict[str, dict[str, float]]]
    paired: dict[str, dict[str, dict[str, float]]]
    extra: dict[str, Any]
    requirements: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def controllers(self) -> tuple[str, ...]:
        """The controllers in study order; the first is the baseline."""
        names = self.attrs.get("controllers")
        if names is not None and len(names):
            return tuple(str(c) for c in names)
        return tuple(self.nominal) or tuple(self.metrics)

    def in_order(self, names: Iterable[str]) -> list[str]:
        """``names`` (controllers) in study order, any not of the study after them."""
        names = list(names)
        return [c for c in self.controllers if c in names] + [
            c for c in names if c not in self.controllers
        ]

    @property
    def labels(self) -> dict[str, str]:
        """controller -> its label in figures and the report."""
        from ductjax.model.controllers import CONTROLLERS

        out = {c: CONTROLLERS[c].label if c in CONTROLLERS else c for c in self.controllers}
        stored = self.attrs.get("controller_labels")
        if stored is not None and len(stored) == len(self.controllers):
            out.update(zip(self.controllers, (str(x) for x in stored)))
        return out

    def kept_times(self, k: int) -> np.ndarray:
        """[k] times [s] of the kept control steps (every ``trace_every``-th control period,
        docs/model.md §10): the nominal run's ``t``, or rebuilt from the config."""
        for run in self.nominal.values():
            t = run["signals"].get("t")
            if t is not None and len(t) == k:
                return np.asarray(t)
        cfg = self.config
        return np.arange(k) * cfg.time.control_dt * cfg.study.trace_every

    def to_pandas(self) -> pandas.DataFrame:
        """The Monte Carlo samples as one long-format table, one row per (sample, controller).

        Columns: ``sample`` (the Monte Carlo index i of docs/model.md §8), ``controller``,
        every drawn parameter of ``/samples`` (the same value on both rows of a sample), then
        every metric of ``/metrics`` with ``status`` (int8). Rows are grouped by controller,
        in study order (the baseline first), each in sample order. ``df.attrs["units"]`` maps each parameter and metric column to
        its unit, ``df.attrs["distributions"]`` each parameter to the distribution it was
        drawn from. A file without Monte Carlo samples (``ductjax simulate``) gives a table
        with the columns and no rows.

        Needs pandas (the ``analysis`` extra). Returns a DataFrame [n_controllers * n_samples
        rows]. Raises ResultsError if the arrays of the file disagree in length.
        """
        pd = _optional("pandas", "Results.to_pandas")
        ctrls, n, names = self._mc_layout()
        cols: dict[str, np.ndarray] = {
            "sample": np.tile(np.arange(n, dtype=np.int64), len(ctrls)),
            "controller": np.repeat(np.array(ctrls, dtype=object), n),
        }
        for p, v in self.samples.items():
            cols[p] = np.tile(v, len(ctrls))
        for m in names:
            cols[m] = _concat([self._metric(c, m, n) for c in ctrls], m)
        df = pd.DataFrame(cols)
        df["controller"] = df["controller"].astype(str)  # one dtype, with or without rows
        df.attrs.update(self._units_attrs(names))
        return df

    def to_xarray(self) -> xarray.Dataset:
        """The Monte Carlo samples as an xarray Dataset, dimensions controller, sample, time.

        Data variables: ``e_pos`` [controller, sample, time] float32 in m (only if the file
        has ``/errors``, i.e. ``store_errors = true``); every metric [controller, sample]
        (``status`` int8); every drawn parameter [sample]. Coordinates: ``controller`` (in
        study order, the baseline first), ``sample`` (the Monte Carlo index), ``time`` [s] of the kept control steps (see
        :meth:`kept_times`). Each variable's ``units`` attribute holds its unit; parameters
        also carry ``distribution``. A file without Monte Carlo samples gives sample length 0.

        Needs xarray and pandas (the ``analysis`` extra). Raises ResultsError if the arrays
        of the file disagree in length.
        """
        xr = _optional("xarray", "Results.to_xarray")
        ctrls, n, names = self._mc_layout()
        units = self._units_attrs(names)
        coords: dict[str, Any] = {"controller": list(ctrls), "sample": np.arange(n, dtype=np.int64)}
        data: dict[str, Any] = {}
        if self.errors:
            e = np.stack([self._checked(f"errors/{c}/e_pos", self.errors[c], n) for c in ctrls])
            coords["time"] = (
                "time",
                self.kept_times(e.shape[2]),
                {"units": "s", "long_name": "time of the kept control samples"},
            )
            data["e_pos"] = (
                ("controller", "sample", "time"),
                e,
                {"units": "m", "long_name": "position error"},
            )
        for m in names:
            arr = np.stack([self._metric(c, m, n) for c in ctrls]) if ctrls else np.empty((0, n))
            data[m] = (("controller", "sample"), arr, {"units": units["units"][m]})
        for p, v in self.samples.items():
            data[p] = (
                ("sample",),
                v,
                {"units": units["units"][p], "distribution": units["distributions"].get(p, "")},
            )
        keep = ("schema", "ductjax_version", "created", "seed", "dtype", "config")
        attrs = {k: self.attrs[k] for k in keep if k in self.attrs} | {"source": str(self.path)}
        return xr.Dataset(data, coords=coords, attrs=attrs)

    # -- the shared layout of to_pandas and to_xarray -----------------------------------------

    def _mc_layout(self) -> tuple[tuple[str, ...], int, list[str]]:
        """(controllers in study order, n_samples, metric names) of the Monte Carlo part of
        the file (HDF5 lists /metrics by name, not in study order)."""
        ctrls = tuple(self.in_order(self.metrics)) or self.controllers
        first = next(iter(self.metrics.values()), None) or self.samples
        n = len(next(iter(first.values()))) if first else 0
        names = [m for m in metric_names() if not self.metrics or m in self.metrics[ctrls[0]]]
        names += [m for m in (self.metrics[ctrls[0]] if self.metrics else ()) if m not in names]
        for p, v in self.samples.items():
            self._checked(f"samples/{p}", v, n)
        clash = set(self.samples) & (set(names) | {"sample", "controller"})
        if clash:
            raise ResultsError(f"{self.path}: parameter and metric names overlap: {sorted(clash)}")
        return ctrls, n, names

    def _metric(self, c: str, m: str, n: int) -> np.ndarray:
        """[n] metric ``m`` of controller ``c`` (status as int8); empty if the file has no
        Monte Carlo samples."""
        v = self.metrics.get(c, {}).get(m)
        if v is None:
            if n:
                raise ResultsError(f"{self.path}: /metrics/{c}/{m} is missing")
            v = np.zeros(0, np.int8 if m == "status" else np.float64)
        v = self._checked(f"metrics/{c}/{m}", v, n)
        return v.astype(np.int8, copy=False) if m == "status" else v

    def _checked(self, name: str, v: np.ndarray, n: int) -> np.ndarray:
        if len(v) != n:
            raise ResultsError(f"{self.path}: /{name} has {len(v)} samples, expected {n}")
        return np.asarray(v)

    def _units_attrs(self, names: Iterable[str]) -> dict[str, dict[str, str]]:
        """The ``units`` of every parameter and metric and the ``distributions`` of the
        parameters (docs/model.md §7, §10)."""
        dists = {u.name: u.describe() for u in self.config.uncertainty}
        units = {p: PARAMETERS[p].unit if p in PARAMETERS else "" for p in self.samples}
        units |= {m: metric_units().get(m, "") for m in names}
        return {"units": units, "distributions": {p: dists.get(p, "") for p in self.samples}}


def _concat(parts: list[np.ndarray], name: str) -> np.ndarray:
    """``parts`` end to end (an empty float array, int8 for status, if there are none)."""
    if parts:
        return np.concatenate(parts)
    return np.zeros(0, np.int8 if name == "status" else np.float64)


def _optional(module: str, what: str) -> Any:
    """Import an optional package of the ``analysis`` extra, or say which extra installs it.

    The ModuleNotFoundError keeps the missing package's ``name``, so that the CLI maps it to
    its extra as it does for every optional package.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError(
            f"{what} needs the optional package {exc.name}: pip install 'ductjax[analysis]'",
            name=exc.name,
        ) from exc


def read_tree_file(path: str | os.PathLike) -> dict[str, Any]:
    """The tree that :func:`~ductjax.store.schema.write_tree_file` wrote at ``path``
    (datasets as numpy arrays, ``"attrs"`` holding the attributes)."""
    with h5py.File(path, "r") as f:
        return _tree(f)


#: What a damaged file can make h5py or numpy raise while it is read.
_READ_ERRORS = (
    OSError,
    KeyError,
    ValueError,
    TypeError,
    IndexError,
    AttributeError,
    RuntimeError,
    ArithmeticError,
    MemoryError,
)
_SUMMARY_STATS = ("mean", "std", "p05", "p50", "p95", "ci95_lo", "ci95_hi", "n_ok")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def open_results(path: str | os.PathLike) -> Results:
    """Read a results file, and check that its parts fit together (docs/results-format.md).

    Raises:
        ResultsError: if the file is missing, a folder, not HDF5, of none of
            :data:`READABLE_SCHEMAS`, truncated or otherwise damaged, without its ``config``
            attribute, or with arrays whose lengths disagree with ``n_samples``.
    """
    path = Path(path)
    if path.is_dir():
        raise ResultsError(f"{path}: is a folder, not a results file")
    if not path.is_file():
        raise ResultsError(f"{path}: no such results file")
    try:
        if not h5py.is_hdf5(path):
            raise ResultsError(f"{path}: not an HDF5 file")
        with h5py.File(path, "r") as f:
            r = _read(path, f)
        _check_shapes(r)
        return r
    except ResultsError:
        raise
    except StudyError as exc:
        raise ResultsError(f"{path}: its config attribute is not a valid study: {exc}") from exc
    except _READ_ERRORS as exc:
        raise ResultsError(
            f"{path}: damaged or truncated results file ({type(exc).__name__}: {_one_line(exc)})"
        ) from exc


def _read(path: Path, f: h5py.File) -> Results:
    schema = f.attrs.get("schema")
    if schema not in READABLE_SCHEMAS:
        raise ResultsError(
            f"{path}: schema is {schema!r}, expected one of {', '.join(READABLE_SCHEMAS)}"
        )
    attrs = _attrs(f)
    if not isinstance(attrs.get("config"), str):
        raise ResultsError(f"{path}: has no config attribute (the study it was computed from)")
    config = study_from_toml_text(attrs["config"])

    def groups(name: str) -> dict[str, h5py.Group]:
        return dict(f[name].items()) if name in f else {}

    nominal = {
        c: {"metrics": _attrs(g), "signals": {k: g[k][()] for k in g}}
        for c, g in groups("nominal").items()
    }
    samples = {k: v[()] for k, v in groups("samples").items()}
    metrics = {c: {k: g[k][()] for k in g} for c, g in groups("metrics").items()}
    traces = {c: {k: g[k][()] for k in g} for c, g in groups("traces").items()}
    errors = {c: g["e_pos"][()] for c, g in groups("errors").items()}
    summary = {
        c: {k: _attrs(g[k]) for k in g} for c, g in groups("summary").items() if c != "paired"
    }
    paired_group = groups("summary").get("paired", {})
    if schema == "ductjax-study/1":  # /summary/paired/<metric>: backstepping − ipd
        paired = {"backstepping_ipd": {k: _attrs(v) for k, v in paired_group.items()}}
        paired = {c: ms for c, ms in paired.items() if ms}
    else:
        paired = {c: {k: _attrs(v) for k, v in g.items()} for c, g in paired_group.items()}
    known = {"nominal", "samples", "metrics", "traces", "errors", "summary", "requirements"}
    extra = {k: _tree(v) for k, v in f.items() if k not in known and isinstance(v, h5py.Group)}
    requirements = _tree(f["requirements"]) if "requirements" in f else {}
    return Results(
        path=path,
        config=config,
        attrs=attrs,
        nominal=nominal,
        samples=samples,
        metrics=metrics,
        traces=traces,
        errors=errors,
        summary=summary,
        paired=paired,
        extra=extra,
        requirements=requirements,
    )


def _check_shapes(r: Results) -> None:
    """Every per-sample array has ``n_samples`` rows, every controller its metrics and
    summary, every signal of a controller one length: what the report and the summary rely
    on. A file that fails this was not written by ductjax whole."""

    def bad(what: str) -> ResultsError:
        return ResultsError(f"{r.path}: inconsistent results file: {what}")

    n = r.attrs.get("n_samples")
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
        raise bad(f"n_samples attribute is {n!r}")
    for k, v in r.samples.items():
        if np.ndim(v) != 1 or len(v) != n:
            raise bad(f"/samples/{k} has shape {np.shape(v)}, expected ({n},)")
    # A file holds a subset of the declared metrics, status always: one written before a
    # metric was declared reads with that metric absent (no schema change for an addition).
    summarised = metric_names(kind=VALUE)
    for c, ms in r.metrics.items():
        if "status" not in ms:
            raise bad(f"/metrics/{c}/status is missing")
        for k, v in ms.items():
            if np.ndim(v) != 1 or len(v) != n:
                raise bad(f"/metrics/{c}/{k} has shape {np.shape(v)}, expected ({n},)")
        for k in (k for k in summarised if k in ms):
            stats = r.summary.get(c, {}).get(k)
            if stats is None or any(s not in stats for s in _SUMMARY_STATS):
                raise bad(f"/summary/{c}/{k} is missing or incomplete")
    for c, e in r.errors.items():
        if np.ndim(e) != 2 or len(e) != n:
            raise bad(f"/errors/{c}/e_pos has shape {np.shape(e)}, expected ({n}, K)")
    for group, per in (
        ("nominal", {c: v["signals"] for c, v in r.nominal.items()}),
        ("traces", r.traces),
    ):
        for c, sig in per.items():
            shapes = {np.shape(v) for v in sig.values()}
            missing = [k for k in SIGNAL_NAMES if k not in sig]
            if missing or len(shapes) != 1:
                raise bad(f"/{group}/{c} signals are missing or of unequal shapes")
    for c, v in r.nominal.items():
        missing = [k for k in ("status",) if k not in v["metrics"]]
        if missing:
            raise bad(f"/nominal/{c} lacks the metric attributes {missing}")


def is_finished(path: str | os.PathLike) -> bool:
    """True if ``path`` is a ductjax results file (HDF5 of our schema that opens)."""
    path = Path(path)
    try:
        if not path.is_file() or not h5py.is_hdf5(path):
            return False
        with h5py.File(path, "r") as f:
            return f.attrs.get("schema") in READABLE_SCHEMAS
    except OSError:  # truncated or unreadable
        return False


def has_metrics(path: str | os.PathLike) -> bool:
    """True if the results file ``path`` holds a finished Monte Carlo study (``/metrics``)."""
    with h5py.File(path, "r") as f:
        return "metrics" in f


def existing_config(path: str | os.PathLike) -> StudyConfig | None:
    """The study of the results file already at ``path``, or None if nothing is there;
    checked by every writing command before it computes.

    Raises:
        ResultsError: ``path`` is a folder, or a file that is not a readable ductjax results
            file. Such a file is never replaced, ``--overwrite`` or not: it may be anything.
    """
    path = Path(path)
    if not os.path.lexists(path):
        return None
    if path.is_dir():
        raise ResultsError(f"{path}: is a folder; give a file name as --out")
    if not is_finished(path):
        raise ResultsError(
            f"{path}: exists and is not a ductjax results file; it is never replaced, even "
            f"with --overwrite (remove it, or give another --out)"
        )
    return read_config(path)


def read_config(path: str | os.PathLike) -> StudyConfig:
    """The study a results file was computed from (its ``config`` attribute), read alone.

    Raises:
        ResultsError: if the file is missing or not a readable ductjax results file.
    """
    path = Path(path)
    if not is_finished(path):
        raise ResultsError(f"{path}: not a ductjax results file")
    try:
        with h5py.File(path, "r") as f:
            text = f.attrs.get("config")
            if not isinstance(text, str):
                raise ResultsError(
                    f"{path}: has no config attribute (the study it was computed from)"
                )
            return study_from_toml_text(text)
    except ResultsError:
        raise
    except StudyError as exc:
        raise ResultsError(f"{path}: its config attribute is not a valid study: {exc}") from exc
    except _READ_ERRORS as exc:
        raise ResultsError(f"{path}: damaged results file ({_one_line(exc)})") from exc
