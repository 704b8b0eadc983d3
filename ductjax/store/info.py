"""What a results file holds, read with h5py alone (no JAX, no study code, well under a
second): the study, the schema, the groups present, the sample counts, the requirement
verdicts and the provenance (docs/results-format.md); the text of ``ductjax info``."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

__all__ = ["RUN_GROUPS", "describe"]

#: The groups ``ductjax run`` writes, in the order ``ductjax info`` lists them; every other
#: top-level group is an analysis group (docs/results-format.md, "Who writes a group"). Kept
#: here, in the store's one module that imports nothing heavy, so that the schema and
#: ``ductjax info`` read the same list.
RUN_GROUPS = ("samples", "metrics", "traces", "errors", "summary", "requirements", "nominal")

#: the root attributes that say where and how the file was made
_PROVENANCE = ("created", "ductjax_version", "jax_version", "backend", "devices", "dtype")


def _text(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _names(v: Any) -> list[str]:
    return [_text(x) for x in v] if v is not None else []


def describe(path: str | Path) -> str:
    """The text ``ductjax info`` prints for the results file ``path``.

    Raises:
        OSError: not a readable HDF5 file.
        ValueError: an HDF5 file that is not a ductjax results file.
    """
    import h5py
    import numpy as np

    with h5py.File(path, "r") as f:
        attrs = f.attrs
        if "schema" not in attrs:
            raise ValueError(f"{path}: not a ductjax results file (no schema attribute)")
        try:
            study = tomllib.loads(_text(attrs.get("config", ""))).get("study", {})
        except tomllib.TOMLDecodeError:
            study = {}
        ctrls = _names(attrs.get("controllers"))
        n = int(attrs.get("n_samples", 0))
        lines = [
            f"{path}: study {study.get('name', '?')!s}, schema {_text(attrs['schema'])}",
            f"  samples: {n or 'none (the nominal run only)'} (seed {attrs.get('seed', '?')}), "
            f"controllers: {', '.join(ctrls) or 'none'}",
        ]
        groups = sorted(f)
        study_groups = [g for g in RUN_GROUPS if g in f]
        analysis = [g for g in groups if g not in RUN_GROUPS]
        lines.append(f"  groups: {', '.join('/' + g for g in study_groups) or 'none'}")
        lines.append(f"  analysis groups: {', '.join('/' + g for g in analysis) or 'none'}")
        if "samples" in f:
            lines.append(f"  /samples: {len(f['samples'])} uncertain parameters")
        for c in ctrls:
            status = f.get(f"metrics/{c}/status")
            if status is None:
                continue
            s = np.asarray(status[()])
            tr = f.get(f"traces/{c}/t")
            traced = f", {tr.shape[0]} traced" if tr is not None and tr.ndim == 2 else ""
            lines.append(
                f"  /metrics/{c}: {s.size} samples, {int((s == 0).sum())} ok, "
                f"{int((s == 1).sum())} non-finite, {int((s == 2).sum())} diverged{traced}"
            )
        if "requirements" in f:
            from ductjax.base.verdict_table import format_verdicts
            from ductjax.store.tree import read_tree

            table = format_verdicts(read_tree(f["requirements"], datasets=False))
            lines += ["  " + x for x in table.splitlines()]
        prov = [f"{k} {_text(attrs[k])}" for k in _PROVENANCE if k in attrs]
        if "wall_time_s" in attrs:
            prov.append(f"wall time {float(attrs['wall_time_s']):.1f} s")
        lines.append(f"  provenance: {', '.join(prov) or 'none'}")
    return "\n".join(lines)
