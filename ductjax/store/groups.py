"""The groups of a finished results file: writing one (:func:`write_group`, rewritten
fresh, by the one merge policy of an analysis group), the one rule for the file a command
writes into (:func:`target_file`, :func:`ensure_study_file`), and the one writer of every
analysis command (:func:`analysis`, :class:`AnalysisJob`; docs/results-format.md, "Who
writes a group")."""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ductjax.base.atomic import replacing
from ductjax.model.config import StudyConfig
from ductjax.store.info import RUN_GROUPS
from ductjax.store.journal import Journal
from ductjax.store.partial import controller_code
from ductjax.store.reader import (
    Results,
    _tree,
    existing_config,
    is_finished,
    open_results,
    read_config,
)
from ductjax.store.schema import (
    Provenance,
    ResultsError,
    _atomic_h5,
    _write_tree,
    provenance,
    write_nominal,
    write_results,
    writer_lock,
)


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
    *,
    samples: Mapping[str, np.ndarray],
) -> Path:
    """A new file with the root attributes and ``/samples`` only, for a group computed without
    a finished study (``sensitivity --out`` before ``run``)."""
    path = Path(path)
    with _atomic_h5(path) as f:
        write_results(f, config, prov, n_samples=config.study.n_samples, samples=samples)
    return path


def target_file(
    config: StudyConfig,
    out: str | os.PathLike | None,
    study_arg: str,
    *,
    overwrite: bool = False,
    need_file: bool = False,
) -> Path:
    """The results file a command that adds its group writes to (sensitivity, tune, gsa,
    verify, worst-case, margin, rare), checked before anything runs: the one rule.

    Without ``out`` it is the study's own results file, which must exist. With ``out`` it is
    that file: an existing results file must come from the same study (the same
    :meth:`~ductjax.model.config.StudyConfig.fingerprint`: samples, model and engine; the
    sections that only steer one command do not count), and a missing one is made by
    :func:`ensure_study_file`.

    ``overwrite``: a results file of another study is accepted, to be replaced by one of
    this study (:func:`analysis` replaces it under the lock); a folder or a file that is not
    a ductjax results file is still refused.
    ``need_file``: the command reads the file and makes none (``verify``), so a refusal names
    no ``--out`` nor ``--overwrite``.

    Raises:
        ResultsError: no results file without ``out``, a file of another study (without
            ``overwrite``), a folder or a file that is not a ductjax results file.
    """
    path = config.default_out() if out is None else Path(out)
    existing = existing_config(path)
    if existing is None and out is None:
        raise ResultsError(
            f"{path}: no results file for study {config.name!r}; run `ductjax run {study_arg}` "
            + ("first" if need_file else "first, or give --out FILE.h5 for a new file")
        )
    if existing is not None and existing.fingerprint() != config.fingerprint() and not overwrite:
        raise ResultsError(
            f"{path}: was computed from a different study (samples or model differ); "
            + (
                "give the results file of this study"
                if need_file
                else "give another --out, or --overwrite to replace it"
            )
        )
    return path


@contextlib.contextmanager
def locked_target(
    config: StudyConfig,
    out: str | os.PathLike | None,
    study_arg: str,
    *,
    overwrite: bool = False,
    need_file: bool = False,
) -> Iterator[Path]:
    """:func:`target_file` under its writer lock, for a command that holds the lock while it
    computes: checked before the lock is taken (taking it makes the folder, which a refused
    target must not get) and again under it (another writer may have changed the file)."""
    kw = {"overwrite": overwrite, "need_file": need_file}
    with writer_lock(target_file(config, out, study_arg, **kw)):
        yield target_file(config, out, study_arg, **kw)


def ensure_study_file(
    config: StudyConfig,
    path: str | os.PathLike,
    draws: Callable[[StudyConfig], Mapping[str, np.ndarray]] | None,
    *,
    replace: bool = False,
) -> Path:
    """Make ``path`` (chosen by :func:`target_file`) if it does not exist, or, with
    ``replace``, if it is a results file of another study (replaced atomically): the root attributes
    and ``/samples``, copied from the study's own results file when that is of this study,
    else ``draws(config)``, the study's samples (parameter -> [n_samples], as
    :func:`ductjax.analysis.study.study_draws` gives them), so that a group written to it reads alone.
    ``draws`` is called only then: the store runs no engine of its own.

    Raises:
        TypeError: the file must be drawn and ``draws`` is None.
    """
    path = Path(path)
    if path.exists():
        existing = existing_config(path) if replace else None
        if existing is None or existing.fingerprint() == config.fingerprint():
            return path
    src = config.default_out()
    if is_finished(src) and read_config(src).fingerprint() == config.fingerprint():
        copy_study_core(src, path)
    elif draws is None:
        raise TypeError(f"{path}: a new results file needs the study's draws (none given)")
    else:
        write_study_core(path, config, provenance(0.0), samples=draws(config))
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
        draws: the study's samples for a target made from nothing (:func:`ensure_study_file`).
    """

    def __init__(
        self,
        config: StudyConfig,
        target: Path,
        group: str,
        *,
        draws: Callable[[StudyConfig], Mapping[str, np.ndarray]] | None = None,
    ) -> None:
        self.config = config
        self.target = target
        self.group = group
        self.draws = draws
        self.rewritten = False
        self._journals: list[Journal] = []

    def results(self) -> Results | None:
        """The target as it is now, or None while it does not exist. Under the lock, so no
        other process changes it before :meth:`write`."""
        return open_results(self.target) if self.target.exists() else None

    def journal(self, settings: Mapping[str, Any]) -> Journal:
        """The opened :class:`~ductjax.store.journal.Journal` of this analysis (``<target>.<group>
        .partial/``), keyed by the study's fingerprint and ``settings`` (everything else the
        units depend on: the command's flags, its study section); removed by :meth:`write`
        once the group is written."""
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
        ensure_study_file(self.config, self.target, self.draws)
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
    draws: Callable[[StudyConfig], Mapping[str, np.ndarray]] | None = None,
    overwrite: bool = False,
) -> Iterator[AnalysisJob]:
    """The one writer of every analysis command (sensitivity, tune, gsa, verify, worst-case,
    margin, rare): the study's writer lock held from before the command computes until its
    group is written, the target (:func:`target_file`) checked before the lock is taken and
    again under it, so that the group lands only in a file of the same study::

        with store.analysis(
            config, args.out, args.study, group="worst_case", draws=study_draws
        ) as job:
            results = job.results()           # the target's samples and metrics, or None
            journal = job.journal({...})      # the command's settings
            trees = compute(...)
            job.write(trees)                  # {controller: subtree} merged into /worst_case

    ``need_file``: the target must exist (``verify`` reads its metrics). ``draws``: the
    study's samples, for a target made from nothing (:func:`ensure_study_file`;
    :func:`ductjax.analysis.study.study_draws`). ``overwrite``: a results file of another study at
    ``out`` is replaced, before anything is computed, by a file of this study (its root
    attributes and ``/samples``), which the group is then written into.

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

    kw = {"overwrite": overwrite, "need_file": need_file}
    check(target_file(config, out, study_arg, **kw))  # before the lock
    with locked_target(config, out, study_arg, **kw) as target:
        if overwrite:  # another study's file: this study's in its place, before computing
            ensure_study_file(config, target, draws, replace=True)
        yield AnalysisJob(config, check(target), group, draws=draws)


def inputs_unchanged(
    path: str | os.PathLike,
    config: StudyConfig,
    samples: Mapping[str, np.ndarray],
    *,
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
