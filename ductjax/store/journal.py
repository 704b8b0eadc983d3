"""The finished units of a long analysis, committed beside its results file, so that a kill
loses at most the unit being computed (docs/results-format.md, "Analyses in progress").

An analysis command (``margin``, ``worst-case``, ``tune``, ``gsa``, ``rare``) cuts its work
into units: a bisection step, a search, a descent step, a Saltelli block, a subset level. Each
finished unit is one small HDF5 file in ``<out>.<name>.partial/``, written at a temporary name
and renamed into place (:func:`ductjax.base.atomic.replacing`), so the folder holds only whole units.
The same command, rerun, reads the units back and computes only what is missing; a unit holds
every value (and random-generator state) the rest of the computation reads, so the result is
bitwise that of an uninterrupted run.

``key.json`` records what the units depend on (the study's fingerprint, the command's settings,
its controllers): units of a run with another key are discarded, never mixed in. The folder is
removed once the command has written its group.

A command opens its journal with ``job.journal(settings)`` inside
:func:`ductjax.store.analysis`, which holds the study's writer lock throughout (so one process
at a time writes a journal) and removes the folder once ``job.write`` has written the group.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ductjax.base.atomic import replacing
from ductjax.store.reader import read_tree_file
from ductjax.store.schema import write_tree_file

__all__ = ["Journal"]

_UNIT_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


class Journal:
    """The committed units of one analysis of the results file ``out``.

    Args:
        out: the results file the analysis writes its group into.
        name: the analysis (its group name: "margin", "worst_case", ...).
        key: JSON-serialisable description of everything the units depend on; a journal left
            with another key is discarded by :meth:`open`.
    """

    def __init__(self, out: str | Path, name: str, key: Mapping[str, Any]) -> None:
        self.out = Path(out)
        self.name = name
        self.dir = self.out.with_name(f"{self.out.name}.{name}.partial")
        self.key = json.loads(json.dumps(key, sort_keys=True, default=str))

    def open(self) -> int:
        """Create the folder, or keep the units of an earlier run with the same key.

        Returns:
            The number of units kept from an earlier run (0 for a fresh start).
        """
        stamp = self.dir / "key.json"
        if self.dir.exists():
            try:
                same = json.loads(stamp.read_text()) == self.key
            except (OSError, ValueError):
                same = False  # killed before the stamp was written: nothing committed
            if not same:
                shutil.rmtree(self.dir)
        if not self.dir.exists():
            self.dir.mkdir(parents=True)
            with replacing(stamp) as tmp:
                tmp.write_text(json.dumps(self.key, sort_keys=True))
        for stale in self.dir.glob("*.tmp-*"):  # a killed writer's temporary
            stale.unlink(missing_ok=True)
        return len(self.units())

    def units(self) -> list[str]:
        """The names of the committed units, sorted."""
        return sorted(p.stem for p in self.dir.glob("*.h5"))

    def _path(self, unit: str) -> Path:
        if not _UNIT_RE.match(unit):
            raise ValueError(f"unit name {unit!r}: letters, digits, '_', '.', '-' only")
        return self.dir / f"{unit}.h5"

    def load(self, unit: str) -> dict[str, Any] | None:
        """The tree :meth:`save` committed as ``unit`` (datasets as numpy arrays, ``"attrs"``
        holding the attributes), or None if it is not committed."""
        path = self._path(unit)
        if not path.exists():
            return None
        return read_tree_file(path)

    def save(self, unit: str, tree: Mapping[str, Any]) -> None:
        """Commit ``unit`` atomically: a mapping of dataset names to arrays, of sub-group
        names to nested mappings, ``"attrs"`` to attributes (as ``store.write_group``)."""
        write_tree_file(self._path(unit), tree)

    def remove(self) -> None:
        """Drop the folder (once the analysis's group is written)."""
        shutil.rmtree(self.dir, ignore_errors=True)
