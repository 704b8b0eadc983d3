"""The results file's single rules: which file a command writes into, and how a file is
replaced (fsync of the file and of its folder, nothing left on failure)."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from ductjax import load_study, run_study, store
from ductjax.analysis.study import study_draws
from ductjax.base import atomic
from ductjax.commands import main as cli_main

STUDY = """
[study]
name = "rules"
n_samples = 4
chunk_size = 4
[time]
horizon = 0.3
[uncertainty]
mu_x = { uniform = [0.08, 0.12] }
"""


@pytest.fixture
def finished(tmp_path):
    toml = tmp_path / "rules.toml"
    toml.write_text(STUDY)
    out = tmp_path / "rules.h5"
    run_study(load_study(toml), out, progress=False)
    return toml, out


@pytest.mark.parametrize(
    "edit",
    [
        "[tuning]\nn_train = 2\n",
        "[sensitivity]\nfd_samples = 1\n",
        "[requirements]\npos_max = 0.05\n",
        "[worst_case]\nn_starts = 2\n",
        "[rare]\nn_per_level = 100\n",
    ],
)
def test_an_analysis_section_edit_keeps_the_file_the_same_study(finished, edit):
    toml, out = finished
    edited = load_study(tomllib.loads(STUDY + edit))
    assert store.target_file(edited, out, str(toml)) == out


@pytest.mark.parametrize("edit", ["seed = 3", "trace_every = 2"])
def test_a_sample_changing_edit_is_another_study(finished, edit):
    toml, out = finished
    other = load_study(tomllib.loads(STUDY.replace("chunk_size = 4", f"chunk_size = 4\n{edit}")))
    with pytest.raises(store.ResultsError, match="different study"):
        store.target_file(other, out, str(toml))


# slow: the default run must stay under 10 min with a cold compilation cache (README); the
# fingerprint rule itself is in the default run (test_an_analysis_section_edit_...)
@pytest.mark.slow
def test_gsa_and_sensitivity_accept_the_same_file_after_a_tuning_edit(finished, capsys):
    """They once disagreed: gsa compared every section, sensitivity left [tuning] out."""
    toml, out = finished
    toml.write_text(STUDY + "[tuning]\nn_train = 2\n[sensitivity]\nfd_samples = 1\n")
    assert cli_main(["gsa", str(toml), "--out", str(out), "--n-base", "2", "-q"]) == 0
    assert cli_main(["sensitivity", str(toml), "--out", str(out), "-q"]) == 0
    with h5py.File(out) as f:
        assert {"gsa", "sensitivity", "metrics"} <= set(f)


def test_a_new_out_file_gets_the_root_and_samples(finished):
    toml, out = finished
    cfg = load_study(toml)
    new = out.with_name("new.h5")
    assert store.target_file(cfg, new, str(toml)) == new and not new.exists()
    store.ensure_study_file(cfg, new, study_draws)
    with h5py.File(new) as f, h5py.File(out) as g:
        assert f.attrs["schema"] == store.SCHEMA
        assert (f["samples/mu_x"][()] == g["samples/mu_x"][()]).all()


def test_a_new_file_holds_the_draws_it_is_given_asked_for_only_when_it_must_be_drawn(
    finished, tmp_path, monkeypatch
):
    """The store runs no engine: ensure_study_file writes the draws its caller gives, and
    asks for them only for a file made from nothing."""
    toml, out = finished
    cfg = load_study(toml)
    given = {"mu_x": np.array([0.081, 0.119, np.nextafter(0.1, 1.0), 0.1])}
    asked = []

    def draws(config):
        asked.append(config.fingerprint())
        return given

    monkeypatch.chdir(tmp_path)  # no results/rules/rules.h5 here: the file is drawn
    new = store.ensure_study_file(cfg, tmp_path / "drawn.h5", draws)
    assert asked == [cfg.fingerprint()]
    with h5py.File(new) as f:
        assert f["samples/mu_x"][()].tobytes() == given["mu_x"].tobytes()
        assert f.attrs["n_samples"] == 4 and "metrics" not in f
    assert store.ensure_study_file(cfg, new, draws) == new and len(asked) == 1  # exists
    with pytest.raises(TypeError, match="needs the study's draws"):
        store.ensure_study_file(cfg, tmp_path / "none.h5", None)
    own = cfg.default_out()
    own.parent.mkdir(parents=True)
    own.write_bytes(out.read_bytes())  # the study's own file: copied, nothing drawn
    copied = store.ensure_study_file(cfg, tmp_path / "copied.h5", draws)
    with h5py.File(copied) as f, h5py.File(out) as g:
        assert f["samples/mu_x"][()].tobytes() == g["samples/mu_x"][()].tobytes()
    assert len(asked) == 1


def test_no_file_without_out_names_the_run_command(tmp_path):
    cfg = load_study({"study": {"name": "x", "out": str(tmp_path / "x.h5")}})
    with pytest.raises(store.ResultsError, match="run `ductjax run s.toml` first"):
        store.target_file(cfg, None, "s.toml")


def test_replacing_fsyncs_the_file_then_the_folder(tmp_path, monkeypatch):
    synced: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    target = tmp_path / "f.txt"
    with store.replacing(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"
    assert synced[0].startswith(str(tmp_path / "f.txt.tmp-"))  # the file, under its temp name
    assert synced[-1] == str(tmp_path)  # then the folder, after the rename
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


def test_replacing_keeps_the_old_file_and_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), store.replacing(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed half-way")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


def test_every_replace_in_the_package_goes_through_replacing():
    """os.replace appears once in the package: inside atomic.replacing."""
    pkg = Path(__file__).resolve().parents[1] / "ductjax"
    hits = [
        (p.relative_to(pkg).as_posix(), n)
        for p in pkg.rglob("*.py")
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if "os.replace(" in line or "os.rename(" in line
    ]
    assert [h[0] for h in hits] == ["base/atomic.py"], hits


def test_the_writer_lock_is_the_bottom_layer_s_and_the_store_refuses_with_a_results_error(
    tmp_path,
):
    """ductjax.base.atomic holds the lock (importing no ductjax module); the store says its
    refusal as a ResultsError, so that a command exits 2 with one line."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "x.h5"  # its folder is a file: the lock cannot be taken
    with pytest.raises(atomic.LockError, match=f"cannot write {out}"), atomic.writer_lock(out):
        pass
    with pytest.raises(store.ResultsError, match=f"cannot write {out}"), store.writer_lock(out):
        pass
    with atomic.writer_lock(tmp_path / "ok.h5"), store.writer_lock(tmp_path / "ok.h5"):
        assert (tmp_path / "ok.h5.lock").exists()  # re-entrant across the two
    assert not (tmp_path / "ok.h5.lock").exists()
