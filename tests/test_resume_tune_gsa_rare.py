"""``tune``, ``gsa`` and ``rare`` killed with SIGKILL after a committed unit of their journal
(ductjax.store.journal; the ``kill_points`` fixture: a middle unit, and with ``-m slow`` the
first and the last), then rerun: the group they write is bitwise that of an uninterrupted
run (README, "Kill it and run it again")."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from ductjax.analysis import rare
from ductjax.store.journal import Journal

ROOT = Path(__file__).resolve().parents[1]

#: One tiny study for the three commands (one controller, 1 s), so that gsa and rare run the
#: same compiled forward program.
STUDY = """
[study]
name = "tiny"
n_samples = 8
chunk_size = 8
controllers = ["backstepping"]
trace_samples = 0
[time]
horizon = 1.0
substeps = 2
[tuning]
steps = 3
n_train = 8
n_heldout = 8
[requirements]
pos_max = 0.02
[rare]
p0 = 0.5
n_per_level = 16
max_levels = 3
curve_down_to = 1e-3
seed = 4
"""

#: Runs ``ductjax.commands.main(argv[2:])``, SIGKILLed right after its argv[1]-th commit of
#: a journal unit: the deterministic stand-in for a kill at that point. ``A... --then B...``
#: first runs command A to its end in the same process (the uninterrupted run, whose
#: programs the killed one then reuses).
KILLED_AFTER = """
import os, signal, sys
from ductjax.store import journal
from ductjax.commands import main
k, n, save, argv = int(sys.argv[1]), [0], journal.Journal.save, sys.argv[2:]
if "--then" in argv:
    assert main(argv[: argv.index("--then")]) == 0
    argv = argv[argv.index("--then") + 1 :]
def save_then_die(self, unit, tree):
    save(self, unit, tree)
    n[0] += 1
    if n[0] == k:
        os.kill(os.getpid(), signal.SIGKILL)
journal.Journal.save = save_then_die
sys.exit(main(argv))
"""

#: Wall-clock attributes: this session's time, not part of the result.
WALL_CLOCK = {"seconds", "wall_time_s"}


def _run(cwd: Path, *argv: str, kill_after: int = 0) -> subprocess.CompletedProcess:
    # the children share the machine's compilation cache (ductjax.base.cache), as a command does
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    head = ["-c", KILLED_AFTER, str(kill_after)] if kill_after else ["-m", "ductjax"]
    return subprocess.run(
        [sys.executable, *head, *argv], cwd=cwd, env=env, capture_output=True, text=True
    )


def _group(path: Path, name: str) -> dict[str, object]:
    """Every dataset (dtype, shape, bytes) and attribute of ``/name``, wall clock left out."""
    out: dict[str, object] = {}

    def attrs(key: str, obj: h5py.HLObject) -> None:
        for a, v in obj.attrs.items():
            if a not in WALL_CLOCK:
                num = isinstance(v, np.ndarray | np.generic) and v.dtype.kind in "fiub"
                out[f"{key}@{a}"] = (v.dtype.str, v.tobytes()) if num else repr(v)

    def visit(key: str, obj: h5py.HLObject) -> None:
        attrs(key, obj)
        if isinstance(obj, h5py.Dataset):
            v = obj[()]
            num = v.dtype.kind in "fiub"
            out[key] = (v.dtype.str, v.shape, v.tobytes() if num else repr(v.tolist()))

    with h5py.File(path, "r") as f:
        attrs("", f[name])
        f[name].visititems(visit)
    return out


def _check_resumes(tmp_path, kill_points, command, group, what, n_units, *flags):
    """SIGKILL ``command`` after each of ``kill_points`` (each run resuming the one before),
    then run it to the end: ``/group`` is bitwise that of one run."""
    (tmp_path / "tiny.toml").write_text(STUDY)
    one = [command, "tiny.toml", "--out", "one.h5", *flags, "--then"]  # the first process only
    out = tmp_path / "out.h5"
    partial = tmp_path / f"out.h5.{group}.partial"
    committed = 0
    for k in kill_points(n_units, (n_units + 1) // 2):
        r = _run(
            tmp_path, *one, command, "tiny.toml", "--out", "out.h5", *flags,
            kill_after=k - committed,
        )  # fmt: skip
        assert r.returncode == -signal.SIGKILL, r.stderr
        assert (tmp_path / "one.h5").exists() and not (
            tmp_path / f"one.h5.{group}.partial"
        ).exists()
        one = []
        # only what was missing was computed: k units in all, none written twice
        assert len(Journal(out, group, {}).units()) == k
        if committed:
            assert f"resuming {command}: {committed} finished {what}\n" in r.stderr
        committed = k
    assert not out.exists()  # the group is written only at the end
    last = _run(tmp_path, command, "tiny.toml", "--out", "out.h5", *flags)
    assert last.returncode == 0, last.stderr
    assert f"resuming {command}: {committed} finished {what}\n" in last.stderr
    assert not partial.exists()
    a, b = _group(tmp_path / "one.h5", group), _group(out, group)
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k] == b[k], k


def test_tune_resumes_bitwise_after_a_kill(tmp_path, kill_points):
    # steps 0..3 of the descent, one unit each
    _check_resumes(tmp_path, kill_points, "tune", "tuning", "descent steps", 4)


def test_gsa_resumes_bitwise_after_a_kill(tmp_path, kill_points):
    # N (D + 2) = 2 (7 + 2) = 18 rows in blocks of chunk_size 8: 3 blocks
    _check_resumes(tmp_path, kill_points, "gsa", "gsa", "Saltelli blocks", 3, "--n-base", "2")


def test_rare_resumes_bitwise_after_a_kill(tmp_path, kill_points):
    # levels 0, 1 and 2 run their samples; level 3 is max_levels, where it stops
    _check_resumes(tmp_path, kill_points, "rare", "rare", "subset levels", 3)


def test_subset_simulation_resumed_at_any_level_is_bitwise_one_without_a_journal(tmp_path):
    """The estimator alone, stopped (an exception in g) after k limit-state calls, then rerun
    with the same journal: every field bitwise that of a run without a journal."""

    def g(z, keys):
        return z.sum(axis=1) / np.sqrt(3.0) - 2.0 + 0.01 * (keys % 3)

    kw = dict(p0=0.1, n_per_level=100, seed=3, curve_down_to=1e-4)
    plain = rare.subset_simulation(g, 3, **kw)
    assert plain.n_levels >= 4

    class Stop(Exception):
        pass

    for k in (1, 12, 25):
        journal = Journal(tmp_path / f"s{k}.h5", "rare", {})
        journal.open()
        calls = [0]

        def stopping(z, keys, calls=calls, k=k):
            calls[0] += 1
            if calls[0] > k:
                raise Stop
            return g(z, keys)

        with pytest.raises(Stop):
            rare.subset_simulation(stopping, 3, journal=journal, **kw)
        assert 0 < len(journal.units()) < plain.n_levels
        again = rare.subset_simulation(g, 3, journal=journal, **kw)
        for f in dataclasses.fields(plain):
            x, y = getattr(plain, f.name), getattr(again, f.name)
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and x.shape == y.shape, f.name
                assert x.tobytes() == y.tobytes(), f.name
            else:
                assert x == y, f.name
