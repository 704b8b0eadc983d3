"""HDF5 results (spec §9, schema "ductjax-study/1"). The only module that imports h5py.

Crash safety. A results file is only ever created by writing ``<out>.tmp-<pid>`` and then
``os.replace``-ing it onto ``<out>``, so ``<out>`` is at every moment either absent, the old
file, or a complete new one. A Monte Carlo study in progress lives in ``<out>.partial/``:

    study.toml                        the resolved config (with its fingerprint) of the study
    nominal.h5, traces.h5             written once each, atomically
    chunk_<start>_<stop>.h5           /samples, /metrics, /errors of samples [start, stop)

Each file there is committed atomically, so a kill at any moment loses at most the chunk being
computed. Rerunning the same study resumes from what is there; assembling writes ``<out>``
atomically and then removes the directory.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import re
import shutil
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

from ductjax.config import StudyConfig, StudyError, study_from_toml_text
from ductjax.metrics import METRIC_NAMES, METRIC_UNITS
from ductjax.params import PLANT_UNITS
from ductjax.rollout import SIGNAL_NAMES, SIGNAL_UNITS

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
    "is_finished",
    "write_group",
    "copy_study_core",
    "write_study_core",
    "read_config",
]

SCHEMA = "ductjax-study/1"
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
        default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    )


def _atomic_h5(path: Path):
    """Context manager: an h5py.File at a temp name, fsync'ed and os.replace'd on success."""

    class _Ctx:
        def __enter__(self):
            path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
            self.f = h5py.File(self.tmp, "w")
            return self.f

        def __exit__(self, exc_type, exc, tb):
            self.f.close()
            if exc_type is not None:
                self.tmp.unlink(missing_ok=True)
                return False
            with open(self.tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(self.tmp, path)
            _fsync_dir(path.parent)
            return False

    return _Ctx()


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_root(f: h5py.File, config: StudyConfig, prov: Provenance, n_samples: int) -> None:
    """The root attributes of spec §9."""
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


def write_nominal(f: h5py.File, nominal: Mapping[str, tuple[dict, dict]]) -> None:
    """``/nominal/<controller>/``: signals as datasets, metrics as attributes."""
    for ctrl, (metrics, signals) in nominal.items():
        g = f.require_group(f"nominal/{ctrl}")
        for name in SIGNAL_NAMES:
            ds = g.create_dataset(name, data=np.asarray(signals[name]))
            ds.attrs["units"] = SIGNAL_UNITS[name]
        for name in METRIC_NAMES:
            g.attrs[name] = np.asarray(metrics[name])


def _write_signals(g: h5py.Group, signals: Mapping[str, np.ndarray]) -> None:
    for name in SIGNAL_NAMES:
        ds = g.create_dataset(name, data=np.asarray(signals[name]), **_COMPRESSION)
        ds.attrs["units"] = SIGNAL_UNITS[name]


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
        write_root(f, config, prov, n_samples)
        write_nominal(f, nominal)
    return path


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
        paired: metric -> {mean, ci95_lo, ci95_hi, win_rate, n}.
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
    paired: dict[str, dict[str, float]]
    extra: dict[str, Any]
    requirements: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def controllers(self) -> tuple[str, ...]:
        return tuple(self.nominal) or tuple(self.metrics)


def _attrs(obj: Any) -> dict[str, Any]:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in obj.attrs.items()}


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


def open_results(path: str | os.PathLike) -> Results:
    """Read a results file.

    Raises:
        ResultsError: if the file is missing, not HDF5, or not of schema ``ductjax-study/1``.
    """
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"{path}: no such results file")
    if not h5py.is_hdf5(path):
        raise ResultsError(f"{path}: not an HDF5 file")
    with h5py.File(path, "r") as f:
        schema = f.attrs.get("schema")
        if schema != SCHEMA:
            raise ResultsError(f"{path}: schema is {schema!r}, expected {SCHEMA!r}")
        attrs = _attrs(f)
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
        paired = {k: _attrs(v) for k, v in groups("summary").get("paired", {}).items()}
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


def is_finished(path: str | os.PathLike) -> bool:
    """True if ``path`` is a readable ductjax results file."""
    path = Path(path)
    if not path.is_file() or not h5py.is_hdf5(path):
        return False
    with h5py.File(path, "r") as f:
        return f.attrs.get("schema") == SCHEMA


def write_group(path: str | os.PathLike, name: str, tree: Mapping[str, Any]) -> None:
    """Add (or replace) the top-level group ``name`` of a finished results file, atomically.

    ``tree`` maps dataset names to arrays and sub-group names to nested mappings; the key
    ``"attrs"`` of any mapping holds that group's attributes. Strings become UTF-8 datasets.
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    shutil.copyfile(path, tmp)
    try:
        with h5py.File(tmp, "a") as f:
            if name in f:
                del f[name]
            _write_tree(f.create_group(name), tree)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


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
        write_root(f, config, prov, config.study.n_samples)
        write_samples(f, config, samples)
    return path


def write_samples(f: h5py.File, config: StudyConfig, samples: Mapping[str, np.ndarray]) -> None:
    """``/samples/<parameter>`` with its units and distribution (spec §9)."""
    units = {u.name: u for u in config.uncertainty}
    for k, v in samples.items():
        ds = f.create_dataset(f"samples/{k}", data=np.asarray(v))
        ds.attrs["units"] = PLANT_UNITS[k]
        ds.attrs["distribution"] = units[k].describe()


def read_config(path: str | os.PathLike) -> StudyConfig:
    """The study a results file was computed from (its ``config`` attribute), read alone.

    Raises:
        ResultsError: if the file is missing or not of schema ``ductjax-study/1``.
    """
    path = Path(path)
    if not is_finished(path):
        raise ResultsError(f"{path}: not a ductjax results file")
    with h5py.File(path, "r") as f:
        return study_from_toml_text(f.attrs["config"])


# ----------------------------------------------------------------------------------------
# A study in progress


_CHUNK_RE = re.compile(r"^chunk_(\d{10})_(\d{10})\.h5$")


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
        if self.dir.exists() and not stamp.exists():
            shutil.rmtree(self.dir)  # killed before the stamp was written: nothing committed
        if self.dir.exists():
            if stamp.read_text().splitlines()[:1] != [mine]:
                if not discard:
                    raise StudyError(
                        f"{self.dir}: holds a partial study from a different configuration; "
                        f"rerun with --overwrite to discard it, or give another --out"
                    )
                shutil.rmtree(self.dir)
        if not stamp.exists():
            self.dir.mkdir(parents=True, exist_ok=True)
            tmp = stamp.with_name(f"study.toml.tmp-{os.getpid()}")
            tmp.write_text(f"{mine}\n{config.to_toml()}")
            os.replace(tmp, stamp)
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
        paired: Mapping[str, Mapping[str, float]],
        groups: Mapping[str, Mapping[str, Any]] | None = None,
        root_attrs: Mapping[str, Any] | None = None,
        n_used: int | None = None,
    ) -> Path:
        """Write the finished ``<out>`` atomically from the committed pieces; ``groups`` maps
        further top-level group names to trees as :func:`write_group` takes them
        (``/requirements``); ``root_attrs`` are added to the root's (a stopped study's
        ``stop_reason``, ``n_samples_cap``); ``n_used``: the samples [0, n_used) a stopped
        study used (default n_samples)."""
        n = config.study.n_samples if n_used is None else n_used
        ranges = self.completed()
        if not ranges or ranges[0][0] != 0 or ranges[-1][1] != n or any(
            a[1] != b[0] for a, b in zip(ranges, ranges[1:])
        ):
            raise RuntimeError(f"{self.dir}: chunks do not cover samples [0, {n})")
        samples, metrics = self.load_metrics()
        with _atomic_h5(self.out) as f:
            write_root(f, config, prov, n)
            with h5py.File(self.dir / "nominal.h5", "r") as src:
                src.copy("nominal", f)
            write_samples(f, config, samples)
            for c, ms in metrics.items():
                for k in METRIC_NAMES:
                    ds = f.create_dataset(f"metrics/{c}/{k}", data=ms[k], **_COMPRESSION)
                    ds.attrs["units"] = METRIC_UNITS[k]
            if self.has("traces"):
                with h5py.File(self.dir / "traces.h5", "r") as src:
                    src.copy("traces", f)
            if config.study.store_errors:
                self._copy_errors(f, config, ranges, n)
            for c, ms in summary.items():
                for k, stats in ms.items():
                    g = f.require_group(f"summary/{c}/{k}")
                    for sk, sv in stats.items():
                        g.attrs[sk] = sv
            for k, stats in paired.items():
                g = f.require_group(f"summary/paired/{k}")
                for sk, sv in stats.items():
                    g.attrs[sk] = sv
            for name, tree in (groups or {}).items():
                _write_tree(f.create_group(name), tree)
            for k, v in (root_attrs or {}).items():
                f.attrs[k] = v
        return self.out

    def truncate(self, n: int) -> None:
        """Drop the committed chunks at or after sample ``n`` (a study that stopped at n,
        resumed from a run that had gone further)."""
        for start, stop in self.completed():
            if start >= n:
                (self.dir / f"chunk_{start:010d}_{stop:010d}.h5").unlink()

    def _copy_errors(self, f: h5py.File, config: StudyConfig, ranges: Iterable,
                     n: int) -> None:
        for c in config.study.controllers:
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
