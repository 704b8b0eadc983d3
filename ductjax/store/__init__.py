"""HDF5 results (docs/model.md, "Results file"; schema "ductjax-study/2"; files of schema
"ductjax-study/1" are still read). The only package that imports h5py.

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

The package, one module per job (each name below is re-exported here, so ``store.X`` is the
way to call it):

- :mod:`ductjax.store.schema`: the layout and its one writer (:func:`write_results`), the
  provenance, the writer lock;
- :mod:`ductjax.store.reader`: :class:`Results`, :func:`open_results`, the tables of
  pandas and xarray, the small readers;
- :mod:`ductjax.store.groups`: :func:`write_group`, the file a command writes into
  (:func:`target_file`, :func:`ensure_study_file`), :func:`analysis`;
- :mod:`ductjax.store.partial`: :class:`PartialStore`, a study in progress;
- :mod:`ductjax.store.info`: what ``ductjax info`` prints, read with h5py alone;
- :mod:`ductjax.store.journal`: the :class:`~ductjax.store.journal.Journal` of an analysis in
  progress (imported as ``ductjax.store.journal``).

The atomic replace itself is :mod:`ductjax.base.atomic`'s, shared with the cache and the report.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Where each name of the package lives. Read on first use (a module ``__getattr__``), so that
#: a reader that needs h5py alone (``ductjax info``: :mod:`ductjax.store.info`) imports
#: neither the study code nor JAX.
_HOME: dict[str, str] = {
    "remove_stale_temporaries": "ductjax.base.atomic",
    "replacing": "ductjax.base.atomic",
    "AnalysisJob": "ductjax.store.groups",
    "analysis": "ductjax.store.groups",
    "analysis_groups": "ductjax.store.groups",
    "copy_study_core": "ductjax.store.groups",
    "ensure_study_file": "ductjax.store.groups",
    "inputs_unchanged": "ductjax.store.groups",
    "locked_target": "ductjax.store.groups",
    "replace_nominal": "ductjax.store.groups",
    "target_file": "ductjax.store.groups",
    "write_group": "ductjax.store.groups",
    "write_study_core": "ductjax.store.groups",
    "PartialStore": "ductjax.store.partial",
    "controller_code": "ductjax.store.partial",
    "Results": "ductjax.store.reader",
    "existing_config": "ductjax.store.reader",
    "has_metrics": "ductjax.store.reader",
    "is_finished": "ductjax.store.reader",
    "open_results": "ductjax.store.reader",
    "read_config": "ductjax.store.reader",
    "read_tree_file": "ductjax.store.reader",
    "_tree": "ductjax.store.reader",
    "READABLE_SCHEMAS": "ductjax.store.schema",
    "RUN_GROUPS": "ductjax.store.info",
    "SCHEMA": "ductjax.store.schema",
    "Provenance": "ductjax.store.schema",
    "ResultsError": "ductjax.store.schema",
    "provenance": "ductjax.store.schema",
    "write_file": "ductjax.store.schema",
    "write_nominal": "ductjax.store.schema",
    "write_results": "ductjax.store.schema",
    "write_root": "ductjax.store.schema",
    "write_samples": "ductjax.store.schema",
    "write_tree_file": "ductjax.store.schema",
    "writer_lock": "ductjax.store.schema",
    "_write_tree": "ductjax.store.schema",
}


def __getattr__(name: str) -> Any:
    if name in _HOME:
        value = getattr(importlib.import_module(_HOME[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # once
    return value


_SUBMODULES = ("schema", "reader", "groups", "partial", "journal", "info")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME) | set(_SUBMODULES))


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
    "read_tree_file",
    "write_tree_file",
]
