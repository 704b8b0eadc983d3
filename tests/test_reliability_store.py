"""Writing results files safely: nothing lost, one writer per study, one-line errors for the
machine's state, nothing half-written, interrupted reports resumed, damaged files refused."""

import errno
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ductjax import store
from ductjax.commands import main

ROOT = Path(__file__).resolve().parents[1]
# holds /sensitivity, /tuning, /gsa as committed (read through the `committed` fixture)
EVERY_GROUP = "results/paper_mc/paper_mc.h5"
STUDY = (
    '[study]\nname = "tiny"\nn_samples = 16\nchunk_size = 8\n[time]\nhorizon = 2.0\n'
    "[sensitivity]\nfd_samples = 1\n[tuning]\nn_train = 2\nn_heldout = 3\nsteps = 1\n"
)
GROUPS = (
    "errors",
    "gsa",
    "metrics",
    "nominal",
    "samples",
    "sensitivity",
    "summary",
    "traces",
    "tuning",
)


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.fixture(scope="module")
def built(tmp_path_factory, committed):
    """A finished tiny study (16 samples, 2 s), and a copy of it that also holds
    /sensitivity, /tuning and /gsa (copied from the committed paper study's file)."""
    d = tmp_path_factory.mktemp("built")
    study = d / "tiny.toml"
    study.write_text(STUDY)
    plain = d / "plain.h5"
    assert main(["run", str(study), "--out", str(plain), "--no-report"]) == 0
    full = d / "full.h5"
    shutil.copyfile(plain, full)
    with h5py.File(committed(EVERY_GROUP), "r") as src, h5py.File(full, "a") as dst:
        for g in ("sensitivity", "tuning", "gsa"):
            src.copy(g, dst)
    return study, plain, full


@pytest.fixture
def full(built, tmp_path):
    """A fresh copy of the file with every group, and the study file."""
    study, _, src = built
    path = tmp_path / "tiny.h5"
    shutil.copyfile(src, path)
    s = tmp_path / "tiny.toml"
    shutil.copyfile(study, s)
    return s, path


def _groups(path: Path) -> dict[str, bytes]:
    """Each top-level group of ``path`` but /nominal, as the bytes of its datasets."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                v = np.asarray(obj[()])
                out[name] = repr(v.tolist()).encode() if v.dtype.kind == "O" else v.tobytes()

        f.visititems(visit)
    return out


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("ductjax: error: ") and "\n" not in err, err
    return err


# ----------------------------------------------------------------------------------------
# Nothing lost: every writing command against a file that holds every group


def test_simulate_keeps_every_group_of_a_finished_study(full):
    study, path = full
    before = {k: v for k, v in _groups(path).items() if not k.startswith("nominal")}
    assert main(["simulate", str(study), "--out", str(path)]) == 0
    with h5py.File(path, "r") as f:
        assert sorted(f) == sorted(GROUPS)
        assert f.attrs["n_samples"] == 16
    after = {k: v for k, v in _groups(path).items() if not k.startswith("nominal")}
    assert after == before
    r = store.open_results(path)
    assert set(r.nominal) == {"backstepping", "backstepping_ipd"}


def test_simulate_refuses_a_file_of_another_configuration_unless_overwrite(full, capsys):
    study, path = full
    before = path.read_bytes()
    other = study.with_name("other.toml")
    other.write_text(STUDY.replace("horizon = 2.0", "horizon = 1.0"))
    assert main(["simulate", str(other), "--out", str(path)]) == 2
    assert "different study configuration" in _one_line_error(capsys)
    assert path.read_bytes() == before
    assert main(["simulate", str(other), "--out", str(path), "--overwrite"]) == 0
    with h5py.File(path, "r") as f:
        assert list(f) == ["nominal"]


def test_run_refuses_a_finished_study_and_leaves_it_alone(full, capsys):
    study, path = full
    (path.parent / "report.html").write_text("finished")  # newer than the results file
    before = path.read_bytes()
    assert main(["run", str(study), "--out", str(path)]) == 2
    assert "--overwrite" in _one_line_error(capsys)
    assert path.read_bytes() == before


def test_run_completes_a_nominal_file_and_keeps_its_groups(built, tmp_path):
    study, plain, _ = built
    path = tmp_path / "tiny.h5"
    assert main(["simulate", str(study), "--out", str(path)]) == 0
    store.write_group(path, "extra_note", {"attrs": {"by": "hand"}, "x": np.arange(3)})
    assert main(["run", str(study), "--out", str(path), "--no-report"]) == 0
    with h5py.File(path, "r") as f:
        assert f["extra_note"].attrs["by"] == "hand"
        np.testing.assert_array_equal(f["extra_note/x"][()], np.arange(3))
    # The study itself is the one an uninterrupted run into an empty path gives.
    a, b = _groups(path), _groups(plain)
    for k in b:
        assert a[k] == b[k], k


def test_report_changes_no_results_file(full, capsys):
    _, path = full
    before = path.read_bytes()
    assert main(["report", str(path)]) == 0
    assert path.read_bytes() == before
    assert (path.parent / "report.html").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "cmd, extra, group",
    [
        ("sensitivity", [], "sensitivity"),
        ("tune", [], "tuning"),
        ("gsa", ["--n-base", "2"], "gsa"),
    ],
)
def test_group_commands_replace_only_their_group(full, cmd, extra, group):
    study, path = full
    before = _groups(path)
    assert main([cmd, str(study), "--out", str(path), *extra]) == 0
    after = _groups(path)
    with h5py.File(path, "r") as f:
        assert sorted(f) == sorted(GROUPS)
    for k, v in before.items():
        if not k.startswith(group + "/"):
            assert after[k] == v, k


# ----------------------------------------------------------------------------------------
# One writer per study


_HOLDER = """
import sys, time
from ductjax import store
with store.writer_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _hold(out: Path, seconds: float) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(out), str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    assert p.stdout.readline().strip() == "locked"
    return p


def test_a_second_writer_is_refused_at_once(built, tmp_path, capsys):
    study, _, _ = built
    out = tmp_path / "busy" / "tiny.h5"
    holder = _hold(out, 600)
    try:
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "ductjax", "run", str(study), "--out", str(out), "--no-report"],
            capture_output=True,
            text=True,
            env=_env(),
            timeout=300,
            check=False,
        )
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip() == r.stderr.strip().splitlines()[0]
        assert f"in use by process {holder.pid}" in r.stderr
        assert time.perf_counter() - t0 < 120  # refused before it computes anything
        assert not out.exists() and not Path(f"{out}.partial").exists()
        # Every command that writes takes the same lock.
        shutil.copyfile(built[1], out)
        before = out.read_bytes()
        for cmd in (
            ["simulate"],
            ["run", "--overwrite"],
            ["sensitivity"],
            ["tune"],
            ["gsa", "--n-base", "2"],
        ):
            assert main([cmd[0], str(study), "--out", str(out), *cmd[1:]]) == 2, cmd
            assert f"in use by process {holder.pid}" in _one_line_error(capsys), cmd
        assert out.read_bytes() == before
    finally:
        holder.kill()
        holder.wait()


def test_the_lock_of_a_killed_process_is_taken_over(tmp_path):
    out = tmp_path / "s.h5"
    holder = _hold(out, 600)
    holder.kill()  # SIGKILL: its lock file stays, with its pid
    holder.wait()
    lock = Path(f"{out}.lock")
    assert lock.read_text().strip() == str(holder.pid)
    with store.writer_lock(out):
        assert lock.read_text().strip() == str(os.getpid())
    assert not lock.exists()


def test_a_group_is_written_under_the_lock_and_the_lock_is_reentrant(built, tmp_path):
    # write_group takes the study's lock, so it waits for no one silently and never
    # interleaves with another writer.
    out = tmp_path / "s.h5"
    shutil.copyfile(built[1], out)
    before = out.read_bytes()
    holder = _hold(out, 600)
    try:
        with pytest.raises(store.ResultsError, match=f"in use by process {holder.pid}"):
            store.write_group(out, "extra", {"attrs": {"x": 1}})
        assert out.read_bytes() == before
    finally:
        holder.kill()
        holder.wait()
    with store.writer_lock(out):  # a command holding the lock writes its own group
        store.write_group(out, "extra", {"attrs": {"x": 1}})
    assert store.open_results(out).extra["extra"]["attrs"]["x"] == 1
    assert not Path(f"{out}.lock").exists()


@pytest.mark.slow
def test_two_concurrent_runs_one_writes_the_other_is_refused(tmp_path):
    study = tmp_path / "tiny.toml"
    study.write_text(STUDY.replace("n_samples = 16", "n_samples = 64"))
    out = tmp_path / "tiny.h5"
    cmd = [sys.executable, "-m", "ductjax", "run", str(study), "--out", str(out), "--no-report"]
    procs = [
        subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env())
        for _ in range(2)
    ]
    res = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in res)
    assert codes == [0, 2], res
    err = next(e for rc, e in res if rc == 2)
    assert "in use by process" in err or "already exists" in err, err
    assert "Traceback" not in err
    assert store.open_results(out).metrics["backstepping"]["pos_rms"].shape == (64,)
    assert not Path(f"{out}.partial").exists() and not Path(f"{out}.lock").exists()


# ----------------------------------------------------------------------------------------
# One line and exit 2 for the machine's state


@pytest.mark.parametrize("where", ["/proc/ductjax/s.h5", "/sys/ductjax/s.h5", "FILE/s.h5"])
@pytest.mark.parametrize("cmd", ["simulate", "run"])
def test_unwritable_out_is_one_line(built, tmp_path, capsys, where, cmd):
    study, _, _ = built
    (tmp_path / "FILE").write_text("a file where a folder is expected")
    out = where.replace("FILE", str(tmp_path / "FILE"))
    assert main([cmd, str(study), "--out", out]) == 2
    assert "cannot write" in _one_line_error(capsys)


def test_full_disk_during_run_is_one_line_and_resumes(built, tmp_path, capsys, monkeypatch):
    study, plain, _ = built
    out = tmp_path / "tiny.h5"
    real = os.fsync
    calls = []

    def fsync(fd):  # the disk fills up after the nominal run and the first chunk
        calls.append(fd)
        if len(calls) > 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    assert main(["run", str(study), "--out", str(out), "--no-report"]) == 2
    assert "No space left on device" in _one_line_error(capsys)
    assert not out.exists()
    assert not list(tmp_path.rglob("*.tmp-*"))
    monkeypatch.setattr(os, "fsync", real)
    assert main(["run", str(study), "--out", str(out), "--no-report"]) == 0
    assert _groups(out) == _groups(plain)


def test_full_disk_while_adding_a_group_leaves_no_temporary(built, tmp_path, monkeypatch):
    _, plain, _ = built
    path = tmp_path / "s.h5"
    shutil.copyfile(plain, path)
    before = path.read_bytes()

    real, copied = h5py.Group.copy, []

    def copy(self, *args, **kw):  # the disk fills up half-way through the fresh file
        copied.append(args)
        if len(copied) > 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, *args, **kw)

    monkeypatch.setattr(h5py.Group, "copy", copy)
    with pytest.raises(OSError):
        store.write_group(path, "gsa", {"x": np.arange(3)})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


@pytest.fixture
def damaged(built, tmp_path):
    """name -> a damaged copy of the finished tiny study."""
    _, plain, _ = built
    out = {}
    data = plain.read_bytes()
    out["truncated"] = tmp_path / "truncated.h5"
    out["truncated"].write_bytes(data[: len(data) // 2])
    out["no_config"] = tmp_path / "no_config.h5"
    shutil.copyfile(plain, out["no_config"])
    with h5py.File(out["no_config"], "a") as f:
        del f.attrs["config"]
    out["short_metric"] = tmp_path / "short_metric.h5"
    shutil.copyfile(plain, out["short_metric"])
    with h5py.File(out["short_metric"], "a") as f:
        v = f["metrics/backstepping/pos_rms"][()]
        del f["metrics/backstepping/pos_rms"]
        f["metrics/backstepping/pos_rms"] = v[:3]
    return out


@pytest.mark.parametrize("kind", ["truncated", "no_config", "short_metric"])
def test_report_on_a_damaged_file_is_one_line(damaged, kind, capsys):
    path = damaged[kind]
    assert main(["report", str(path)]) == 2
    assert str(path) in _one_line_error(capsys)
    assert not (path.parent / "report.html").exists()


@pytest.mark.parametrize("cmd", [["sensitivity"], ["tune"], ["gsa", "--n-base", "2"]])
def test_group_commands_refuse_a_truncated_file(built, damaged, cmd, capsys):
    study, _, _ = built
    path = damaged["truncated"]
    before = path.read_bytes()
    assert main([cmd[0], str(study), "--out", str(path), *cmd[1:]]) == 2
    assert "not a ductjax results file" in _one_line_error(capsys)
    assert path.read_bytes() == before


# ----------------------------------------------------------------------------------------
# Nothing half-written


@pytest.mark.parametrize("cmd", [["run", "--overwrite", "--no-report"], ["simulate"]])
def test_a_folder_as_out_is_refused_before_computing(built, tmp_path, capsys, cmd):
    study, _, _ = built
    out = tmp_path / "folder.h5"
    out.mkdir()
    assert main([cmd[0], str(study), "--out", str(out), *cmd[1:]]) == 2
    assert "is a folder" in _one_line_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.h5"]


@pytest.mark.parametrize(
    "cmd", [["run", "--overwrite", "--no-report"], ["simulate", "--overwrite"]]
)
def test_overwrite_refuses_a_file_that_is_not_a_results_file(built, tmp_path, capsys, cmd):
    study, _, _ = built
    out = tmp_path / "notes.h5"
    out.write_text("my thesis, not a results file")
    assert main([cmd[0], str(study), "--out", str(out), *cmd[1:]]) == 2
    assert "not a ductjax results file" in _one_line_error(capsys)
    assert out.read_text() == "my thesis, not a results file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.h5"]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporaries_of_dead_processes_are_removed(full, monkeypatch):
    from ductjax.figures import report

    # the page without its figures: the temporaries are removed before it is written, and
    # drawing the figures (the rest of the report's time) decides nothing here
    monkeypatch.setattr(report, "report_figures", lambda results: [])
    study, path = full
    dead, alive = _dead_pid(), os.getppid()
    stale = [path.with_name(f"{path.name}.tmp-{dead}"), path.with_name(f"report.html.tmp-{dead}")]
    live = [path.with_name(f"{path.name}.tmp-{alive}"), path.with_name(f"report.html.tmp-{alive}")]
    for p in stale + live:
        p.write_text("half")
    assert main(["simulate", str(study), "--out", str(path)]) == 0
    assert not stale[0].exists() and live[0].exists()
    assert main(["report", str(path)]) == 0
    assert not stale[1].exists() and live[1].exists()


# ----------------------------------------------------------------------------------------
# An interrupted report is resumed


def test_an_interrupted_report_is_finished_by_the_rerun(built, tmp_path, capsys, monkeypatch):
    from ductjax.figures import report

    study, plain, _ = built
    out = tmp_path / "tiny.h5"
    shutil.copyfile(plain, out)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "render_html", interrupted)
    # two of the figures, both times: what is checked is the page after the interruption
    figures = report.report_figures
    monkeypatch.setattr(report, "report_figures", lambda results: figures(results)[:2])
    # What the rerun of a `run` whose report was interrupted sees: the finished file, no
    # report.html, only the figures drawn so far.
    assert main(["report", str(out)]) == 130
    assert "rerun the same command" in capsys.readouterr().err
    assert not (tmp_path / "report.html").exists() and not list(tmp_path.glob("*.tmp-*"))
    monkeypatch.undo()
    monkeypatch.setattr(report, "report_figures", lambda results: figures(results)[:2])
    before = out.read_bytes()
    assert main(["run", str(study), "--out", str(out)]) == 0
    assert "wrote " + str(tmp_path / "report.html") in capsys.readouterr().out
    assert out.read_bytes() == before
    # Now the report is finished: a third run is refused as before.
    assert main(["run", str(study), "--out", str(out)]) == 2
    assert "--overwrite" in _one_line_error(capsys)


# ----------------------------------------------------------------------------------------
# open_results on mutated files: it reads them or raises ResultsError, nothing else


def _objects(path: Path) -> tuple[list[str], list[tuple[str, str]], list[str]]:
    """(every group and dataset, every (object, attribute), every dataset) of a file."""
    names, attrs, datasets = [], [("/", a) for a in h5py.File(path, "r").attrs], []
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            names.append(name)
            attrs.extend((name, a) for a in obj.attrs)
            if isinstance(obj, h5py.Dataset):
                datasets.append(name)

        f.visititems(visit)
    return names, attrs, datasets


@pytest.fixture(scope="module")
def fuzz_base(built):
    _, plain, _ = built
    return plain, plain.read_bytes(), _objects(plain)


def _mutate(base: Path, data: bytes, objects, kind: str, draw, dst: Path) -> None:
    names, attrs, datasets = objects
    if kind == "flip":
        buf = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= draw(st.integers(1, 255))
        dst.write_bytes(bytes(buf))
    elif kind == "truncate":
        dst.write_bytes(data[: draw(st.integers(0, len(data) - 1))])
    else:
        dst.write_bytes(data)
        with h5py.File(dst, "a") as f:
            if kind == "remove_object":
                del f[draw(st.sampled_from(names))]
            elif kind == "remove_attribute":
                obj, a = draw(st.sampled_from(attrs))
                del f[obj].attrs[a]
            else:  # wrong shape: a dataset cut short, or given an extra axis
                name = draw(st.sampled_from(datasets))
                v = np.asarray(f[name][()])
                del f[name]
                if v.ndim and draw(st.booleans()):
                    v = v[: draw(st.integers(0, max(len(v) - 1, 0)))]
                else:
                    v = v[..., None]
                f[name] = v


# derandomize: the same 60 examples in every run. A random byte flip can land where libhdf5
# itself crashes (a segmentation fault inside h5py's attribute read, seen once in a full run on
# 2026-12-17): no Python-level reader can catch that, so random examples would make the test
# run fail now and then for a reason outside this package.
@settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    kind=st.sampled_from(["flip", "truncate", "remove_object", "remove_attribute", "wrong_shape"]),
    data=st.data(),
)
def test_open_results_reads_a_mutated_file_or_raises_results_error(fuzz_base, tmp_path, kind, data):
    base, raw, objects = fuzz_base
    dst = tmp_path / "mutated.h5"
    _mutate(base, raw, objects, kind, data.draw, dst)
    try:
        r = store.open_results(dst)
    except store.ResultsError as exc:
        assert "\n" not in str(exc) and str(dst) in str(exc)
        return
    n = r.attrs["n_samples"]
    for ms in r.metrics.values():
        assert all(len(v) == n for v in ms.values())
