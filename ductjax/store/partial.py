"""A Monte Carlo study in progress: the ``<out>.partial/`` folder (:class:`PartialStore`) of
committed chunks that a rerun resumes from, and the stamp that ties it to its study and to
its controllers' code."""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ductjax.base.atomic import replacing
from ductjax.model.config import StudyConfig, StudyError
from ductjax.store.schema import (
    _COMPRESSION,
    Provenance,
    _atomic_h5,
    _write_signals,
    write_nominal,
    write_results,
)

_CHUNK_RE = re.compile(r"^chunk_(\d{10})_(\d{10})\.h5$")


#: The stamp line (after the fingerprint) of a partial study with "module:attribute"
#: controllers: each module's source hash, so that it resumes only with the same code.
_CODE_PREFIX = "# controller code"


def controller_code(config: StudyConfig) -> dict[str, str]:
    """module -> source hash of the study's "module:attribute" controllers' modules and the
    modules they import from ``[study] controller_path`` (empty for built-ins: their code is
    the package's, and the fingerprint leaves it out). What a resumable piece of work must
    match besides the fingerprint: the partial study's stamp holds it."""
    from ductjax.model.controllers import is_external, source_digests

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
        *,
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
        *,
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
                n_samples=n,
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
