"""HDF5 results (docs/model.md, "Results file"; schema "ductjax-study/2"; files of schema
"ductjax-study/1" are still read). The only module that imports h5py.

Crash safety. A results file is only ever created by writing ``<out>.tmp-<pid>`` and then
renaming it onto ``<out>`` (:func:`replacing`, the one atomic-replace helper), so ``<out>`` is at every moment either absent, the old
file, or a complete new one. A Monte Carlo study in progress lives in ``<out>.partial/``:

    study.toml                        the resolved config (with its fingerprint) of the study
    nominal.h5, traces.h5             written once each, atomically
    chunk_<start>_<stop>.h5           /samples, /metrics, /errors of samples [start, stop)

Each file there is committed atomically, so a kill at any moment loses at most the chunk being
computed. Rerunning the same study resumes from what is there; assembling writes ``<out>``
atomically and then removes the directory.

One writer per study: every command that writes ``<out>`` or ``<out>.partial/`` holds
:func:`writer_lock` for the whole time (docs/model.md §10, "Who may replace what"); every
analysis command writes its group through :func:`analysis`, the one writer and merge policy
(docs/results-format.md, "Who writes a group").
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import fcntl
import glob
import io
import os
import re
import shutil
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from ductjax.config import StudyConfig, StudyError, study_from_toml_text
from ductjax.metrics import VALUE
from ductjax.metrics import names as metric_names
from ductjax.metrics import units as metric_units
from ductjax.params import PARAMETERS
from ductjax.rollout import SIGNAL_NAMES, SIGNAL_UNITS

if TYPE_CHECKING:  # the "analysis" extra, imported only by the methods that need it
    import pandas
    import xarray

    from ductjax.journal import Journal

__all__ = [
    "SCHEMA",
    "Provenance",
    "Results",
    "ResultsError",
    "write_file",
    "write_nominal",
    "write_root",
    "write_samples",
    "open_results",
    "PartialStore",
    "controller_code",
    "is_finished",
    "write_group",
    "copy_study_core",
    "write_study_core",
    "write_results",
    "provenance",
    "target_file",
    "locked_target",
    "ensure_study_file",
    "replacing",
    "read_config",
    "writer_lock",
    "analysis",
    "AnalysisJob",
    "RUN_GROUPS",
    "inputs_unchanged",
    "analysis_groups",
    "existing_config",
    "has_metrics",
    "replace_nominal",
    "remove_stale_temporaries",
]

SCHEMA = "ductjax-study/2"
#: Older schemas that :func:`open_results` still reads. In "ductjax-study/1" the study had
#: exactly the two built-in controllers and ``/summary/paired/<metric>`` was of
#: backstepping − backstepping_ipd.
READABLE_SCHEMAS = (SCHEMA, "ductjax-study/1")
_COMPRESSION = dict(compression="gzip", compression_opts=4, shuffle=True)


class ResultsError(StudyError):
    """A results file that cannot be read as a ductjax study (exit status 2 at the CLI)."""


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Root attributes that are not the config: how and where the results were computed."""

    ductjax_version: str
    jax_version: str
    backend: str
    devices: int
    wall_time_s: float
    created: str = dataclasses.field(
        default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    )


@contextlib.contextmanager
def replacing(path: str | os.PathLike, tag: str = "") -> Iterator[Path]:
    """The one way a file of the project is replaced: write the yielded temporary
    ``<path>.tmp-<pid>[<tag>]``; on success it is fsync'ed and renamed onto ``path``, and the
    folder is fsync'ed, so that ``path`` is at every moment (and after a power cut) the old
    file or the new one. Whatever fails, no temporary is left. ``tag`` tells apart the
    temporaries of threads of one process that replace the same file."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}{tag}")
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def _atomic_h5(path: Path) -> Iterator[h5py.File]:
    """An h5py.File written at a temporary name and put in place by :func:`replacing`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        with h5py.File(tmp, "w") as f:
            yield f


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


_TMP_RE = re.compile(r"\.tmp-(\d+)$")


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the ``<path>.tmp-<pid>`` files left by killed writers (their pid is gone).

    A writer's temporary is only ever renamed onto ``path`` or removed by that writer, so one
    whose process no longer exists can never become a results file. Returns what was removed.
    """
    path = Path(path)
    removed = []
    for p in path.parent.glob(f"{glob.escape(path.name)}.tmp-*"):
        m = _TMP_RE.search(p.name)
        if m and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1))):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _os_error(path: Path, exc: OSError) -> ResultsError:
    """The machine's refusal (read-only, not a folder, no space, ...) as a one-line error."""
    where = exc.filename if exc.filename is not None else path
    return ResultsError(f"{where}: cannot write {path}: {exc.strerror or exc}")


#: The results files whose writer lock this process holds: the lock is re-entrant, so a
#: command that holds it for its whole run can still write its group with write_group.
_HELD: set[str] = set()


@contextlib.contextmanager
def writer_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive writer's lock of the study whose results file is ``out``.

    One lock covers ``out`` and ``<out>.partial/``: every command that writes a results file
    holds it from before it computes until the file is written (run, simulate, and the
    analysis commands through :func:`analysis`), and :func:`write_group` takes it while it
    writes. The lock is an ``fcntl.flock`` on ``<out>.lock``, which holds the owner's pid; the
    kernel drops it when its process dies however it dies, so a lock file left by a killed
    process is simply taken over. Taking the lock also proves ``out``'s folder writable, and
    clears the temporaries of dead writers. The lock file is removed on release.

    Raises:
        ResultsError: another live process holds the lock ("in use by process N"), or the
            folder cannot be made or written (read-only, under /proc, a file in the way).
    """
    out = Path(out)
    key = os.path.abspath(out)
    if key in _HELD:  # this process holds it already (a command writing a group of its file)
        yield out
        return
    lock = out.with_name(out.name + ".lock")
    while True:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise _os_error(out, exc) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ResultsError(
                f"{out}: in use by process {owner} (another ductjax command is writing this "
                f"study); wait for it to finish, or give another --out"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise _os_error(out, exc) from exc
        # The previous owner may have removed the lock file between our open and our flock:
        # then we hold a lock on a file nobody else can see, so try again on the new one.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        remove_stale_temporaries(out)
        _HELD.add(key)
        yield out
    finally:
        _HELD.discard(key)
        # Unlink before unlocking, so a waiter that opened the old file sees the mismatch.
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)


def write_root(f: h5py.File, config: StudyConfig, prov: Provenance, n_samples: int) -> None:
    """The root attributes of docs/results-format.md."""
    a = f.attrs
    a["schema"] = SCHEMA
    a["ductjax_version"] = prov.ductjax_version
    a["jax_version"] = prov.jax_version
    a["created"] = prov.created
    a["config"] = config.to_toml()
    a["seed"] = config.study.seed
    a["n_samples"] = n_samples
    a["dtype"] = config.study.dtype
    a["backend"] = prov.backend
    a["devices"] = prov.devices
    a["wall_time_s"] = float(prov.wall_time_s)
    # The controllers in study order (the first is the baseline) and their labels, so that a
    # file reads without their code: HDF5 lists groups by name, not in study order.
    ctrls = config.controllers()
    a["controllers"] = np.array([c.name for c in ctrls], dtype=h5py.string_dtype())
    a["controller_labels"] = np.array([c.label for c in ctrls], dtype=h5py.string_dtype())


def write_nominal(f: h5py.File, nominal: Mapping[str, tuple[dict, dict]]) -> None:
    """``/nominal/<controller>/``: signals as datasets, metrics as attributes."""
    for ctrl, (metrics, signals) in nominal.items():
        g = f.require_group(f"nominal/{ctrl}")
        for name in SIGNAL_NAMES:
            ds = g.create_dataset(name, data=np.asarray(signals[name]))
            ds.attrs["units"] = SIGNAL_UNITS[name]
        for name in metric_names():
            g.attrs[name] = np.asarray(metrics[name])


def _write_signals(g: h5py.Group, signals: Mapping[str, np.ndarray]) -> None:
    for name in SIGNAL_NAMES:
        ds = g.create_dataset(name, data=np.asarray(signals[name]), **_COMPRESSION)
        ds.attrs["units"] = SIGNAL_UNITS[name]


def write_results(
    f: h5py.File,
    config: StudyConfig,
    prov: Provenance,
    n_samples: int,
    *,
    nominal: Mapping[str, tuple[dict, dict]] | None = None,
    samples: Mapping[str, np.ndarray] | None = None,
    metrics: Mapping[str, Mapping[str, np.ndarray]] | None = None,
    summary: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
    paired: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
    groups: Mapping[str, Mapping[str, Any]] | None = None,
) -> None:
    """The one writer of the schema (docs/results-format.md): the root attributes and each
    group that is given, with its units, into the new file ``f``.

    ``nominal``: ``/nominal``; ``samples``: ``/samples``; ``metrics``: ``/metrics/<controller>``
    (every declared metric, :func:`ductjax.metrics.names`); ``summary`` and ``paired``: the
    attributes of ``/summary/<controller>/<metric>`` and ``/summary/paired/<controller>/<metric>``;
    ``groups``: further top-level groups as :func:`write_group` takes them."""
    write_root(f, config, prov, n_samples)
    if nominal is not None:
        write_nominal(f, nominal)
    if samples is not None:
        write_samples(f, config, samples)
    for c, ms in (metrics or {}).items():
        units = metric_units()
        for k in metric_names():
            ds = f.create_dataset(f"metrics/{c}/{k}", data=ms[k], **_COMPRESSION)
            ds.attrs["units"] = units[k]
    for c, ms in (summary or {}).items():
        for k, stats in ms.items():
            g = f.require_group(f"summary/{c}/{k}")
            for sk, sv in stats.items():
                g.attrs[sk] = sv
    if paired:
        f.require_group("summary/paired").attrs["baseline"] = config.controller_names[0]
    for c, ms in (paired or {}).items():
        for k, stats in ms.items():
            g = f.require_group(f"summary/paired/{c}/{k}")
            for sk, sv in stats.items():
                g.attrs[sk] = sv
    for name, tree in (groups or {}).items():
        _write_tree(f.create_group(name), tree)


def write_file(
    path: str | os.PathLike,
    config: StudyConfig,
    prov: Provenance,
    nominal: Mapping[str, tuple[dict, dict]],
    n_samples: int = 0,
) -> Path:
    """Write a results file with the root attributes and ``/nominal`` only (``simulate``)."""
    path = Path(path)
    with _atomic_h5(path) as f:
        write_results(f, config, prov, n_samples, nominal=nominal)
    return path


def provenance(wall_time_s: float) -> Provenance:
    """This process's :class:`Provenance` for results computed in ``wall_time_s`` seconds."""
    import jax

    from ductjax import __version__, distributed

    return Provenance(
        ductjax_version=__version__,
        jax_version=jax.__version__,
        backend=jax.default_backend(),
        devices=distributed.device_count(),
        wall_time_s=wall_time_s,
    )


# ----------------------------------------------------------------------------------------
# Reading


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
        from ductjax.controllers import CONTROLLERS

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


def _attrs(obj: Any) -> dict[str, Any]:
    return {k: _plain_attr(v) for k, v in obj.attrs.items()}


def _plain_attr(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray) and v.dtype.kind in "SO":
        return np.array([x.decode() if isinstance(x, bytes) else x for x in v])
    return v


def _tree(g: h5py.Group) -> dict[str, Any]:
    out: dict[str, Any] = {"attrs": _attrs(g)}
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            out[k] = _tree(v)
        else:
            data = v[()]
            if v.dtype.kind in "SO":
                data = np.array([x.decode() if isinstance(x, bytes) else x for x in data])
            out[k] = data
    return out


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


def _rewrite(path: Path, name: str, write: Callable[[h5py.File, h5py.File], None]) -> None:
    """Replace the top-level group ``name`` of the finished file ``path`` (or add it): a
    fresh file gets ``path``'s root attributes and every other top-level group, copied with
    HDF5's object copy (datasets with their stored chunks and filters, so bit for bit), then
    ``write(new, old)`` writes the group; the fresh file is put in place by
    :func:`replacing`, so a full disk half-way leaves the old file and no temporary.

    A fresh file, not an edited copy: HDF5 does not give back the space of a deleted group,
    so a copy with the group deleted and written again would grow at every rewrite."""
    with replacing(path) as tmp:
        with h5py.File(path, "r") as old, h5py.File(tmp, "w") as new:
            for k in old.attrs:
                # the stored type (a UTF-8 string, an int64, ...), not the one numpy reads
                new.attrs.create(k, old.attrs[k], dtype=old.attrs.get_id(k).dtype)
            for k in old:
                if k != name:
                    old.copy(k, new)
            write(new, old)


#: The top-level groups ``ductjax run`` writes; every other group of a results file is an
#: analysis group, added by another command (docs/results-format.md).
RUN_GROUPS = frozenset(
    {"nominal", "samples", "metrics", "traces", "errors", "summary", "requirements"}
)


def _fill_group(
    g: h5py.Group, old: h5py.Group | None, tree: Mapping[str, Any], order: Sequence[str]
) -> None:
    """Write ``tree`` into the new group ``g``; with ``old`` (the group as the file holds it),
    by the one merge policy of an analysis group (docs/results-format.md, "Who writes a
    group"): ``tree``'s members replace their namesakes, every other member of ``old`` (the
    other controllers' subgroups) is copied as it is, the attributes are ``tree``'s alone, and
    an attribute ``controllers`` lists the controllers the merged group holds, in study order
    (``order``)."""
    new = {k: v for k, v in tree.items() if k != "attrs"}
    kept = [k for k in old if k not in new] if old is not None else []
    attrs = dict(tree.get("attrs", {}))
    if old is not None and "controllers" in attrs:
        held = set(kept) | set(new)
        attrs["controllers"] = [c for c in order if c in held]
    _write_tree(g, {"attrs": attrs} if attrs else {})
    for k in kept:
        old.copy(k, g)
    _write_tree(g, new)


def _same_object(a: h5py.Group | h5py.Dataset, b: h5py.Group | h5py.Dataset) -> bool:
    """Whether two HDF5 objects hold the same members, attributes (stored type and bits) and
    datasets (dtype, shape and bits)."""
    if isinstance(a, h5py.Group) != isinstance(b, h5py.Group):
        return False
    if sorted(a.attrs) != sorted(b.attrs) or any(
        a.attrs.get_id(k).dtype != b.attrs.get_id(k).dtype
        or not _same_values(a.attrs[k], b.attrs[k])
        for k in a.attrs
    ):
        return False
    if isinstance(a, h5py.Group):
        return sorted(a) == sorted(b) and all(_same_object(a[k], b[k]) for k in a)
    return a.dtype == b.dtype and a.shape == b.shape and _same_values(a[()], b[()])


def _same_values(x: Any, y: Any) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    if x.shape != y.shape or x.dtype != y.dtype:
        return False
    if x.dtype.kind == "O":
        return x.tolist() == y.tolist()
    return x.tobytes() == y.tobytes()  # bit for bit: NaN equals itself, -0.0 is not 0.0


def _put_group(
    path: Path, name: str, tree: Mapping[str, Any], merge: Sequence[str] | None = None
) -> bool:
    """Write ``/name`` of the finished file ``path`` from ``tree`` (merged into the group as
    the file holds it when ``merge``, the study's controllers, is given: :func:`_fill_group`),
    under the study's writer lock. A group that would come out exactly as the file holds it
    is not written: the file keeps its bytes. Returns whether the file was rewritten."""
    with writer_lock(path):
        with h5py.File(path, "r") as f, h5py.File(io.BytesIO(), "w") as mem:
            old = f.get(name) if merge is not None else None
            _fill_group(mem.create_group(name), old, tree, merge or ())
            if name in f and _same_object(f[name], mem[name]):
                return False
        _rewrite(
            path,
            name,
            lambda new, src: _fill_group(
                new.create_group(name),
                src.get(name) if merge is not None else None,
                tree,
                merge or (),
            ),
        )
    return True


def write_group(path: str | os.PathLike, name: str, tree: Mapping[str, Any]) -> bool:
    """Add (or replace) the top-level group ``name`` of a finished results file, atomically,
    the file rewritten fresh (no larger than a new file of the same content).

    ``tree`` maps dataset names to arrays and sub-group names to nested mappings; the key
    ``"attrs"`` of any mapping holds that group's attributes. Strings become UTF-8 datasets.
    A group that the file already holds exactly so (every member, attribute and dataset bit)
    leaves the file's bytes as they are. Returns whether the file was rewritten.
    """
    # Under the study's writer lock: two commands adding groups to one file (worst-case and
    # rare, say) take turns, and each rewrite starts from the other's finished file.
    return _put_group(Path(path), name, tree)


def replace_nominal(path: str | os.PathLike, nominal: Mapping[str, tuple[dict, dict]]) -> None:
    """Add (or refresh) ``/nominal`` of a finished results file atomically, keeping every
    other group and the root attributes (``simulate`` on a study's own file)."""
    _rewrite(Path(path), "nominal", lambda new, _: write_nominal(new, nominal))


def _write_tree(g: h5py.Group, tree: Mapping[str, Any]) -> None:
    for k, v in tree.items():
        if k == "attrs":
            for ak, av in v.items():
                g.attrs[ak] = av
        elif isinstance(v, Mapping):
            _write_tree(g.create_group(k), v)
        else:
            arr = np.asarray(v)
            if arr.dtype.kind in "UO":
                g.create_dataset(k, data=arr.astype(object), dtype=h5py.string_dtype())
            else:
                g.create_dataset(k, data=arr)


def copy_study_core(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """A new file at ``dst`` with ``src``'s root attributes and ``/samples`` (so that a group
    written to it later can be read alone)."""
    dst = Path(dst)
    with h5py.File(src, "r") as fs, _atomic_h5(dst) as fd:
        for k, v in fs.attrs.items():
            fd.attrs[k] = v
        if "samples" in fs:
            fs.copy("samples", fd)


def write_study_core(
    path: str | os.PathLike,
    config: StudyConfig,
    prov: Provenance,
    samples: Mapping[str, np.ndarray],
) -> Path:
    """A new file with the root attributes and ``/samples`` only, for a group computed without
    a finished study (``sensitivity --out`` before ``run``)."""
    path = Path(path)
    with _atomic_h5(path) as f:
        write_results(f, config, prov, config.study.n_samples, samples=samples)
    return path


# ----------------------------------------------------------------------------------------
# Which file a command writes into


def target_file(config: StudyConfig, out: str | os.PathLike | None, study_arg: str) -> Path:
    """The results file a command that adds its group writes to (sensitivity, tune, gsa,
    verify, worst-case, margin, rare), checked before anything runs: the one rule.

    Without ``out`` it is the study's own results file, which must exist. With ``out`` it is
    that file: an existing results file must come from the same study (the same
    :meth:`~ductjax.config.StudyConfig.fingerprint`: samples, model and engine; the
    sections that only steer one command do not count), and a missing one is made by
    :func:`ensure_study_file`.

    Raises:
        ResultsError: no results file without ``out``, a file of another study, a folder or
            a file that is not a ductjax results file.
    """
    path = config.default_out() if out is None else Path(out)
    existing = existing_config(path)
    if existing is None and out is None:
        raise ResultsError(
            f"{path}: no results file for study {config.name!r}; run `ductjax run {study_arg}` "
            f"first, or give --out FILE.h5 for a new file"
        )
    if existing is not None and existing.fingerprint() != config.fingerprint():
        raise ResultsError(
            f"{path}: was computed from a different study (samples or model differ); "
            f"give another --out"
        )
    return path


@contextlib.contextmanager
def locked_target(
    config: StudyConfig, out: str | os.PathLike | None, study_arg: str
) -> Iterator[Path]:
    """:func:`target_file` under its writer lock, for a command that holds the lock while it
    computes: checked before the lock is taken (taking it makes the folder, which a refused
    target must not get) and again under it (another writer may have changed the file)."""
    with writer_lock(target_file(config, out, study_arg)):
        yield target_file(config, out, study_arg)


def ensure_study_file(config: StudyConfig, path: str | os.PathLike) -> Path:
    """Make ``path`` (chosen by :func:`target_file`) if it does not exist: the root attributes
    and ``/samples``, copied from the study's own results file when that is of this study,
    else drawn here (so that a group written to it reads alone)."""
    path = Path(path)
    if path.exists():
        return path
    src = config.default_out()
    if is_finished(src) and read_config(src).fingerprint() == config.fingerprint():
        copy_study_core(src, path)
    else:
        from ductjax.montecarlo import draw_samples

        draws = draw_samples(config, np.arange(config.study.n_samples))
        write_study_core(path, config, provenance(0.0), draws)
    return path


class AnalysisJob:
    """An analysis command's hold on the results file it adds its group to (made by
    :func:`analysis`, which holds the study's writer lock for the job's whole life).

    Attributes:
        config: the study.
        target: the results file (it may not exist yet: :meth:`write` makes it).
        group: the top-level group the command writes ("worst_case", "margin", ...).
        rewritten: whether :meth:`write` changed the file (False while it has not, and when
            the group came out as the file held it).
    """

    def __init__(self, config: StudyConfig, target: Path, group: str) -> None:
        self.config = config
        self.target = target
        self.group = group
        self.rewritten = False
        self._journals: list[Journal] = []

    def results(self) -> Results | None:
        """The target as it is now, or None while it does not exist. Under the lock, so no
        other process changes it before :meth:`write`."""
        return open_results(self.target) if self.target.exists() else None

    def journal(self, settings: Mapping[str, Any]) -> Journal:
        """The opened :class:`~ductjax.journal.Journal` of this analysis (``<target>.<group>
        .partial/``), keyed by the study's fingerprint and ``settings`` (everything else the
        units depend on: the command's flags, its study section); removed by :meth:`write`
        once the group is written."""
        from ductjax.journal import Journal

        key = {"fingerprint": self.config.fingerprint(), **settings}
        code = controller_code(self.config)
        if code:  # a user controller edited since a kill: its units are not mixed in
            key["controller_code"] = code
        j = Journal(self.target, self.group, key)
        j.open()
        self._journals.append(j)
        return j

    def write(
        self, trees: Mapping[str, Any], *, attrs: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Merge ``trees`` ({member: subtree}, mostly {controller: subtree}; an ``"attrs"``
        key holds the group's attributes, which ``attrs`` replaces if given) into
        ``/<group>`` of the target as the file holds it now, by the one policy of
        docs/results-format.md ("Who writes a group"): the other controllers' subgroups are
        kept, the group's attributes replaced. The target is made first if absent
        (:func:`ensure_study_file`); the file is rewritten fresh, or left byte for byte if
        the group comes out as it is. Then the journals are removed.

        Returns:
            The group as the file now holds it (as :attr:`Results.extra` reads it).
        """
        tree = dict(trees) if attrs is None else dict(trees) | {"attrs": dict(attrs)}
        ensure_study_file(self.config, self.target)
        self.rewritten = _put_group(
            self.target, self.group, tree, merge=self.config.controller_names
        )
        for j in self._journals:
            j.remove()
        with h5py.File(self.target, "r") as f:
            return _tree(f[self.group])


@contextlib.contextmanager
def analysis(
    config: StudyConfig,
    out: str | os.PathLike | None,
    study_arg: str,
    *,
    group: str,
    need_file: bool = False,
) -> Iterator[AnalysisJob]:
    """The one writer of every analysis command (sensitivity, tune, gsa, verify, worst-case,
    margin, rare): the study's writer lock held from before the command computes until its
    group is written, the target (:func:`target_file`) checked before the lock is taken and
    again under it, so that the group lands only in a file of the same study::

        with store.analysis(config, args.out, args.study, group="worst_case") as job:
            results = job.results()           # the target's samples and metrics, or None
            journal = job.journal({...})      # the command's settings
            trees = compute(...)
            job.write(trees)                  # {controller: subtree} merged into /worst_case

    ``need_file``: the target must exist (``verify`` reads its metrics).

    Raises:
        ResultsError: the target is refused (:func:`target_file`), missing with
            ``need_file``, or in use by another process ("in use by process N").
    """

    def check(target: Path) -> Path:
        if need_file and not target.exists():
            raise ResultsError(
                f"{target}: no such results file; run `ductjax run {study_arg}` first"
            )
        return target

    check(target_file(config, out, study_arg))  # before the lock makes its folder
    with locked_target(config, out, study_arg) as target:
        yield AnalysisJob(config, check(target), group)


def inputs_unchanged(
    path: str | os.PathLike,
    config: StudyConfig,
    samples: Mapping[str, np.ndarray],
    metrics: Mapping[str, Mapping[str, np.ndarray]],
) -> bool:
    """Whether the finished file ``path`` is of ``config``'s study (the same fingerprint) and
    its ``/samples`` and ``/metrics`` are bit for bit ``samples`` and ``metrics``: then the
    analysis groups computed on it hold for a file rebuilt from them (``run --overwrite``)."""
    if read_config(path).fingerprint() != config.fingerprint():
        return False

    def arrays(g: h5py.Group | None) -> dict[str, np.ndarray]:
        return {k: v[()] for k, v in g.items()} if g is not None else {}

    def same(have: Mapping[str, np.ndarray], want: Mapping[str, np.ndarray]) -> bool:
        return sorted(have) == sorted(want) and all(
            _same_values(have[k], v) for k, v in want.items()
        )

    with h5py.File(path, "r") as f:
        old_samples = arrays(f.get("samples"))
        old_metrics = {c: arrays(g) for c, g in f.get("metrics", {}).items()}
    return (
        same(old_samples, samples)
        and sorted(old_metrics) == sorted(metrics)
        and all(same(old_metrics[c], ms) for c, ms in metrics.items())
    )


def analysis_groups(path: str | os.PathLike) -> list[str]:
    """The top-level groups of the results file ``path`` that ``run`` does not write
    (``/sensitivity``, ``/tuning``, ``/gsa``, ``/worst_case``, ``/margin``, ``/rare``, ...)."""
    with h5py.File(path, "r") as f:
        return [k for k in f if k not in RUN_GROUPS]


def write_samples(f: h5py.File, config: StudyConfig, samples: Mapping[str, np.ndarray]) -> None:
    """``/samples/<parameter>`` with its units and distribution (docs/results-format.md)."""
    units = {u.name: u for u in config.uncertainty}
    for k, v in samples.items():
        ds = f.create_dataset(f"samples/{k}", data=np.asarray(v))
        ds.attrs["units"] = PARAMETERS[k].unit
        ds.attrs["distribution"] = units[k].describe()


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


# ----------------------------------------------------------------------------------------
# A study in progress


_CHUNK_RE = re.compile(r"^chunk_(\d{10})_(\d{10})\.h5$")


#: The stamp line (after the fingerprint) of a partial study with "module:attribute"
#: controllers: each module's source hash, so that it resumes only with the same code.
_CODE_PREFIX = "# controller code"


def controller_code(config: StudyConfig) -> dict[str, str]:
    """module -> source hash of the study's "module:attribute" controllers' modules and the
    modules they import from ``[study] controller_path`` (empty for built-ins: their code is
    the package's, and the fingerprint leaves it out). What a resumable piece of work must
    match besides the fingerprint: the partial study's stamp holds it."""
    from ductjax.controllers import is_external, source_digests

    modules = [e.partition(":")[0] for e in config.study.controllers if is_external(e)]
    if not modules:
        return {}
    config.controllers()  # imported (already, for a config from load_study)
    return source_digests(modules, config.study.controller_path)


def _stamped_code(lines: list[str]) -> dict[str, str]:
    """The module -> source hash table of a partial study's stamp lines (empty: none)."""
    if len(lines) < 2 or not lines[1].startswith(_CODE_PREFIX):
        return {}
    return dict(item.split("=", 1) for item in lines[1][len(_CODE_PREFIX) :].split())


class PartialStore:
    """The ``<out>.partial/`` directory of a Monte Carlo study in progress."""

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.dir = self.out.with_name(self.out.name + ".partial")

    # -- lifecycle -------------------------------------------------------------------------

    def open(self, config: StudyConfig, discard: bool = False) -> None:
        """Create the directory, or resume an existing one from this configuration.

        A partial study from the *same* configuration is always resumed (so rerunning a killed
        ``ductjax run ... --overwrite`` loses nothing); one from another configuration is
        discarded if ``discard``, else refused.

        Raises:
            StudyError: if a partial study from another configuration is there and
                ``discard`` is false.
        """
        stamp = self.dir / "study.toml"
        mine = f"# fingerprint {config.fingerprint()}"
        code = controller_code(config)
        if self.dir.exists() and not stamp.exists():
            shutil.rmtree(self.dir)  # killed before the stamp was written: nothing committed
        if self.dir.exists():
            lines = stamp.read_text().splitlines()
            if lines[:1] != [mine]:
                if not discard:
                    raise StudyError(
                        f"{self.dir}: holds a partial study from a different configuration; "
                        f"rerun with --overwrite to discard it, or give another --out"
                    )
                shutil.rmtree(self.dir)
            elif (old := _stamped_code(lines)) != code:
                if not discard:
                    changed = sorted(set(old.items()) ^ set(code.items()))
                    raise StudyError(
                        f"{self.dir}: holds a partial study whose chunks ran other controller "
                        f"code (module {', '.join(dict(changed))} changed since); rerun with "
                        f"--overwrite to discard the partial study, or give another --out"
                    )
                shutil.rmtree(self.dir)
        if not stamp.exists():
            self.dir.mkdir(parents=True, exist_ok=True)
            line = "".join(f" {k}={v}" for k, v in code.items())
            head = f"{mine}\n{_CODE_PREFIX}{line}" if code else mine
            with replacing(stamp) as tmp:
                tmp.write_text(f"{head}\n{config.to_toml()}")
        for stale in self.dir.glob("*.tmp-*"):  # left by a killed writer
            stale.unlink(missing_ok=True)

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    # -- chunks ----------------------------------------------------------------------------

    def completed(self) -> list[tuple[int, int]]:
        """The sample ranges [start, stop) already committed, sorted."""
        out = []
        for p in self.dir.glob("chunk_*.h5"):
            m = _CHUNK_RE.match(p.name)
            if m:
                out.append((int(m.group(1)), int(m.group(2))))
        return sorted(out)

    def save_chunk(
        self,
        start: int,
        stop: int,
        samples: Mapping[str, np.ndarray],
        metrics: Mapping[str, Mapping[str, np.ndarray]],
        errors: Mapping[str, np.ndarray] | None,
        seconds: float = 0.0,
    ) -> None:
        """Commit samples [start, stop); ``seconds`` is the time spent computing them."""
        with _atomic_h5(self.dir / f"chunk_{start:010d}_{stop:010d}.h5") as f:
            f.attrs["seconds"] = float(seconds)
            for k, v in samples.items():
                f.create_dataset(f"samples/{k}", data=v)
            for c, ms in metrics.items():
                for k, v in ms.items():
                    f.create_dataset(f"metrics/{c}/{k}", data=v)
            for c, e in (errors or {}).items():
                f.create_dataset(f"errors/{c}/e_pos", data=e)

    def has(self, name: str) -> bool:
        return (self.dir / f"{name}.h5").exists()

    def elapsed(self) -> float:
        """Compute time [s] of every piece committed so far, over all sessions."""
        total = 0.0
        for p in self.dir.glob("*.h5"):
            with h5py.File(p, "r") as f:
                total += float(f.attrs.get("seconds", 0.0))
        return total

    def save_nominal(self, nominal: Mapping[str, tuple[dict, dict]], seconds: float = 0.0) -> None:
        with _atomic_h5(self.dir / "nominal.h5") as f:
            f.attrs["seconds"] = float(seconds)
            write_nominal(f, nominal)

    def save_traces(
        self, traces: Mapping[str, Mapping[str, np.ndarray]], seconds: float = 0.0
    ) -> None:
        with _atomic_h5(self.dir / "traces.h5") as f:
            f.attrs["seconds"] = float(seconds)
            for c, sig in traces.items():
                _write_signals(f.require_group(f"traces/{c}"), sig)

    def load_metrics(self) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
        """(samples, metrics) concatenated over all committed chunks, in sample order."""
        samples: dict[str, list] = {}
        metrics: dict[str, dict[str, list]] = {}
        for start, stop in self.completed():
            with h5py.File(self.dir / f"chunk_{start:010d}_{stop:010d}.h5", "r") as f:
                for k, v in f.get("samples", {}).items():
                    samples.setdefault(k, []).append(v[()])
                for c, g in f["metrics"].items():
                    for k, v in g.items():
                        metrics.setdefault(c, {}).setdefault(k, []).append(v[()])
        return (
            {k: np.concatenate(v) for k, v in samples.items()},
            {c: {k: np.concatenate(v) for k, v in ms.items()} for c, ms in metrics.items()},
        )

    # -- assembly --------------------------------------------------------------------------

    def assemble(
        self,
        config: StudyConfig,
        prov: Provenance,
        summary: Mapping[str, Mapping[str, Mapping[str, float]]],
        paired: Mapping[str, Mapping[str, Mapping[str, float]]],
        groups: Mapping[str, Mapping[str, Any]] | None = None,
        keep: str | os.PathLike | None = None,
        root_attrs: Mapping[str, Any] | None = None,
        n_used: int | None = None,
    ) -> Path:
        """Write the finished ``<out>`` atomically from the committed pieces; ``groups`` maps
        further top-level group names to trees as :func:`write_group` takes them
        (``/requirements``); the top-level groups of the results file ``keep`` that the study
        does not write (``/sensitivity``, ``/tuning``, ``/gsa``, ...) are carried over;
        ``root_attrs`` are added to the root's (a stopped study's ``stop_reason``,
        ``n_samples_cap``); ``n_used``: the samples [0, n_used) a stopped study used (default
        n_samples)."""
        n = config.study.n_samples if n_used is None else n_used
        ranges = self.completed()
        if (
            not ranges
            or ranges[0][0] != 0
            or ranges[-1][1] != n
            or any(a[1] != b[0] for a, b in zip(ranges, ranges[1:]))
        ):
            raise RuntimeError(f"{self.dir}: chunks do not cover samples [0, {n})")
        samples, metrics = self.load_metrics()
        with _atomic_h5(self.out) as f:
            write_results(
                f,
                config,
                prov,
                n,
                samples=samples,
                metrics=metrics,
                summary=summary,
                paired=paired,
                groups=groups,
            )
            # The pieces already written in the schema's layout by write_nominal and
            # _write_signals are copied as they are.
            with h5py.File(self.dir / "nominal.h5", "r") as src:
                src.copy("nominal", f)
            if self.has("traces"):
                with h5py.File(self.dir / "traces.h5", "r") as src:
                    src.copy("traces", f)
            if config.study.store_errors:
                self._copy_errors(f, config, ranges, n)
            if keep is not None:
                with h5py.File(keep, "r") as src:
                    for k in src:
                        if k not in f:
                            src.copy(k, f)
            for k, v in (root_attrs or {}).items():
                f.attrs[k] = v
        return self.out

    def truncate(self, n: int) -> None:
        """Drop the committed chunks at or after sample ``n`` (a study that stopped at n,
        resumed from a run that had gone further)."""
        for start, stop in self.completed():
            if start >= n:
                (self.dir / f"chunk_{start:010d}_{stop:010d}.h5").unlink()

    def _copy_errors(self, f: h5py.File, config: StudyConfig, ranges: Iterable, n: int) -> None:
        for c in config.controller_names:
            ds = None
            for start, stop in ranges:
                with h5py.File(self.dir / f"chunk_{start:010d}_{stop:010d}.h5", "r") as src:
                    e = src[f"errors/{c}/e_pos"][()]
                if ds is None:
                    ds = f.create_dataset(
                        f"errors/{c}/e_pos",
                        shape=(n, e.shape[1]),
                        dtype=np.float32,
                        chunks=(min(n, 256), e.shape[1]),
                        **_COMPRESSION,
                    )
                    ds.attrs["units"] = "m"
                ds[start:stop] = e
