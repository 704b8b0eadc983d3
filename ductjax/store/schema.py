"""The schema of a results file (docs/results-format.md, schema "ductjax-study/2"): the
root attributes and the groups ``ductjax run`` writes (:func:`write_results`, the one writer
of the layout), the provenance, and the study's writer lock."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ductjax.base import atomic
from ductjax.base.atomic import replacing
from ductjax.model.config import StudyConfig, StudyError
from ductjax.model.metrics import names as metric_names
from ductjax.model.metrics import units as metric_units
from ductjax.model.params import PARAMETERS
from ductjax.model.rollout import SIGNAL_NAMES, SIGNAL_UNITS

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
def _atomic_h5(path: Path) -> Iterator[h5py.File]:
    """An h5py.File written at a temporary name and put in place by :func:`replacing`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        with h5py.File(tmp, "w") as f:
            yield f


@contextlib.contextmanager
def writer_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive writer's lock of the study whose results file is ``out``
    (:func:`ductjax.base.atomic.writer_lock`: one lock for ``out`` and ``<out>.partial/``,
    re-entrant within a process, dropped by the kernel when its process dies).

    Raises:
        ResultsError: another live process holds the lock ("in use by process N"), or the
            folder cannot be made or written (read-only, under /proc, a file in the way).
    """
    with contextlib.ExitStack() as held:
        try:
            path = held.enter_context(atomic.writer_lock(out))
        except atomic.LockError as exc:
            raise ResultsError(str(exc)) from exc
        yield path


def write_root(f: h5py.File, config: StudyConfig, prov: Provenance, *, n_samples: int) -> None:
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
    *,
    n_samples: int,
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
    (every declared metric, :func:`ductjax.model.metrics.names`); ``summary`` and ``paired``: the
    attributes of ``/summary/<controller>/<metric>`` and ``/summary/paired/<controller>/<metric>``;
    ``groups``: further top-level groups as :func:`write_group` takes them."""
    write_root(f, config, prov, n_samples=n_samples)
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
    *,
    nominal: Mapping[str, tuple[dict, dict]],
    n_samples: int = 0,
) -> Path:
    """Write a results file with the root attributes and ``/nominal`` only (``simulate``)."""
    path = Path(path)
    with _atomic_h5(path) as f:
        write_results(f, config, prov, n_samples=n_samples, nominal=nominal)
    return path


def provenance(wall_time_s: float) -> Provenance:
    """This process's :class:`Provenance` for results computed in ``wall_time_s`` seconds."""
    import jax

    from ductjax import __version__
    from ductjax.base.jaxsetup import device_count

    return Provenance(
        ductjax_version=__version__,
        jax_version=jax.__version__,
        backend=jax.default_backend(),
        devices=device_count(),
        wall_time_s=wall_time_s,
    )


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


def write_tree_file(path: str | os.PathLike, tree: Mapping[str, Any]) -> None:
    """A new HDF5 file at ``path`` holding ``tree`` (as :func:`write_group` takes it) at its
    root, put in place atomically: the unit files of an analysis journal
    (:mod:`ductjax.store.journal`)."""
    with _atomic_h5(Path(path)) as f:
        _write_tree(f, tree)


def write_samples(f: h5py.File, config: StudyConfig, samples: Mapping[str, np.ndarray]) -> None:
    """``/samples/<parameter>`` with its units and distribution (docs/results-format.md)."""
    units = {u.name: u for u in config.uncertainty}
    for k, v in samples.items():
        ds = f.create_dataset(f"samples/{k}", data=np.asarray(v))
        ds.attrs["units"] = PARAMETERS[k].unit
        ds.attrs["distribution"] = units[k].describe()
