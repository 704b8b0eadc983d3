"""``margin`` (and with ``-m slow`` ``worst-case``, whose searches margin runs) killed (SIGKILL)
after a journal unit (the ``kill_points`` fixture: a middle one, and with ``-m slow`` the first
and the last), then run again: the
rerun computes only the missing units and writes the group bitwise as an uninterrupted run
(docs/results-format.md, "Analyses in progress").

The kill is deterministic: a child process runs the command with ``Journal.save`` wrapped so
that the k-th commit is followed by SIGKILL. The reference run and the reruns are in this
process; the children share its compilation cache, so only the first program of each shape
compiles.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import ductjax
from ductjax.commands import main as cli_main
from ductjax.store import journal as J

pytest.importorskip("optax")

CTRL = "backstepping"

#: The child: the command, killed right after the k-th journal commit. A commit is the
#: ``os.replace`` that puts a unit file in the journal's folder; that call is wrapped, not
#: ``Journal.save``, because a ductjax function patched by a test's code leaves the programs
#: without their key in the executable store (ductjax.engine.program_keys), and every one of
#: them would be traced again.
KILLER = textwrap.dedent(
    """
    import os, signal, sys
    k, n, replace = int(sys.argv[1]), [0], os.replace
    def killing_replace(src, dst, *a, **kw):
        replace(src, dst, *a, **kw)
        if str(dst).endswith(".h5") and os.path.dirname(str(dst)).endswith(".partial"):
            n[0] += 1
            if n[0] == k:
                os.kill(os.getpid(), signal.SIGKILL)
    os.replace = killing_replace
    from ductjax.commands import main
    sys.exit(main(sys.argv[2:]))
    """
)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A 2-second study with two uncertain parameters, the tiny search settings (margin_starts
    = n_starts: the margin's searches run the worst-case search's programs). Its processes
    share the session's compilation cache."""
    root = tmp_path_factory.mktemp("resume")
    p = root / "wc.toml"
    p.write_text(
        textwrap.dedent(
            f"""
            [study]
            name = "wc"
            n_samples = 8
            controllers = ["{CTRL}"]
            [time]
            horizon = 2.0
            [uncertainty]
            mu_y = {{ uniform = [0.3, 0.7] }}
            mu_x = {{ uniform = [0.05, 0.15] }}
            [requirements]
            pos_max = 0.05
            [worst_case]
            n_starts = 2
            steps = 2
            learning_rate = 1.0
            n_disturbances = 1
            margin_starts = 2
            margin_steps = 2
            """
        )
    )
    return p


def counted_run(monkeypatch, argv: list[str]) -> int:
    """Run ``argv`` here; the number of journal commits it made (unit files put in place in
    a journal's folder: see KILLER)."""
    n = [0]
    replace = os.replace

    def counting(src, dst, *a, **kw):
        replace(src, dst, *a, **kw)
        if str(dst).endswith(".h5") and Path(dst).parent.name.endswith(".partial"):
            n[0] += 1

    monkeypatch.setattr(os, "replace", counting)
    assert cli_main(argv) == 0
    monkeypatch.setattr(os, "replace", replace)
    return n[0]


def group(path, name: str) -> tuple[dict, dict]:
    """(datasets, attrs without the wall-clock ``seconds``) of ``/name``, by path."""
    data, attrs = {}, {}
    with h5py.File(path, "r") as f:

        def visit(k, v):
            if isinstance(v, h5py.Dataset):
                data[k] = v[()]
            attrs[k] = {a: x for a, x in v.attrs.items() if a != "seconds"}

        f[name].visititems(visit)
        attrs[""] = {a: x for a, x in f[name].attrs.items() if a != "seconds"}
    return data, attrs


def assert_same_group(a, b, name: str) -> None:
    (da, aa), (db, ab) = group(a, name), group(b, name)
    assert sorted(da) == sorted(db) and sorted(aa) == sorted(ab)
    for k in da:
        assert da[k].dtype == db[k].dtype and da[k].tobytes() == db[k].tobytes(), k
    for k in aa:
        assert sorted(aa[k]) == sorted(ab[k]), k
        for a in aa[k]:
            x, y = np.asarray(aa[k][a]), np.asarray(ab[k][a])
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (k, a, x, y)


@pytest.mark.parametrize(
    ("command", "name", "flags", "what"),
    [
        # -m slow: margin's searches are the worst-case search's units, journal and programs
        pytest.param("worst-case", "worst_case", [], "searches", marks=pytest.mark.slow),
        ("margin", "margin", ["--parameters", "1"], "bisection steps"),
    ],
)
def test_killed_after_a_unit_resumes_bitwise(
    study, tmp_path, monkeypatch, capsys, command, name, flags, what, kill_points
):
    ref = tmp_path / "ref.h5"
    n = counted_run(monkeypatch, [command, str(study), "--out", str(ref), *flags, "--quiet"])
    assert n >= 4
    if name == "margin":  # the premise: a bisection ran, in the box and per parameter
        with h5py.File(ref, "r") as f:
            g = f["margin"][CTRL]["pos_max"]
            assert "alpha_hi" in g.attrs and "alpha_hi" in g["per_parameter"]["mu_y"].attrs
    assert not J.Journal(ref, name, {}).dir.exists()  # removed with the group written
    capsys.readouterr()
    for k in kill_points(n, n // 2):
        out = tmp_path / f"k{k}.h5"
        argv = [command, str(study), "--out", str(out), *flags, "--quiet"]
        child = subprocess.run(
            [sys.executable, "-c", KILLER, str(k), *argv],
            env=os.environ | {"PYTHONPATH": str(Path(ductjax.__file__).parents[1])},
            capture_output=True,
            text=True,
        )
        assert child.returncode == -signal.SIGKILL, child.stderr
        journal = J.Journal(out, name, {})
        assert journal.dir.is_dir() and len(journal.units()) >= 1
        # the rerun makes exactly the commits the killed run had not made: nothing twice
        assert counted_run(monkeypatch, argv) == n - k
        err = capsys.readouterr().err
        assert f"resuming {command}: " in err and f" finished {what}" in err, err
        assert_same_group(ref, out, name)
        assert not journal.dir.exists()


def test_a_journal_changes_no_bit_and_its_units_name_their_controller(study, tmp_path):
    from ductjax.analysis import worstcase as W
    from ductjax.analysis.margin import run_margins
    from ductjax.model.config import load_study

    config = load_study(study)
    journal = J.Journal(tmp_path / "r.h5", "margin", {"k": 1})
    journal.open()
    args = (config, (CTRL,), {"pos_max": 0.05})
    opts = dict(samples={}, metrics={}, extra={}, n_parameters=0)
    plain = run_margins(*args, **opts)[0][CTRL]["pos_max"]
    kept = run_margins(*args, **opts, journal=journal)[0][CTRL]["pos_max"]
    for a, b in ((plain.at_one, kept.at_one), (plain.at_hi, kept.at_hi)):
        for f in ("x", "value", "history", "best_per_start", "grad_u", "n_simulations"):
            assert np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes()
    assert (plain.alpha_lo, plain.alpha_hi) == (kept.alpha_lo, kept.alpha_hi)
    steps = [u for u in journal.units() if ".search_" in u and not u.endswith(".ascent")]
    assert len(steps) == plain.n_searches and steps[0] == f"{CTRL}.pos_max.box.search_00"
    assert W.unit_name("my.ctrl-1", "pos_max") == "my-2e-ctrl-2d-1.pos_max"
