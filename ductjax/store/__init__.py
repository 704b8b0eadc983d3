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
- :mod:`ductjax.store.journal`: the :class:`~ductjax.journal.Journal` of an analysis in
  progress (imported as ``ductjax.journal``).

The atomic replace itself is :mod:`ductjax.atomic`'s, shared with the cache and the report.
"""

from __future__ import annotations

from ductjax.atomic import remove_stale_temporaries, replacing
from ductjax.store.groups import (
    AnalysisJob,
    analysis,
    analysis_groups,
    copy_study_core,
    ensure_study_file,
    inputs_unchanged,
    locked_target,
    replace_nominal,
    target_file,
    write_group,
    write_study_core,
)
from ductjax.store.partial import PartialStore, controller_code
from ductjax.store.reader import (
    Results,
    existing_config,
    has_metrics,
    is_finished,
    open_results,
    read_config,
    read_tree_file,
)
from ductjax.store.reader import (
    _tree as _tree,  # kept importable from here, as from the single module it was
)
from ductjax.store.schema import READABLE_SCHEMAS as READABLE_SCHEMAS
from ductjax.store.schema import (
    RUN_GROUPS,
    SCHEMA,
    Provenance,
    ResultsError,
    provenance,
    write_file,
    write_nominal,
    write_results,
    write_root,
    write_samples,
    write_tree_file,
    writer_lock,
)
from ductjax.store.schema import _write_tree as _write_tree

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
