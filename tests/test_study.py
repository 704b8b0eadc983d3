"""The study runner: HDF5 layout, resume after SIGKILL, refusals, statistics."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import ductjax
from ductjax import store
from ductjax.base import stats
from ductjax.model.config import StudyError
from ductjax.model.metrics import METRIC_NAMES
from ductjax.model.rollout import SIGNAL_NAMES

ROOT = Path(__file__).resolve().parents[1]


def _toml(d: dict) -> str:
    lines = []
    for section, table in d.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            lines.append(f"{k} = {v!r}".replace("'", '"').replace("True", "true"))
    return "\n".join(lines) + "\n"


def _cli(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "ductjax", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    cfg = {
        "study": {
            "name": "s",
            "n_samples": 10,
            "chunk_size": 4,
            "trace_samples": 3,
            "trace_every": 5,
        },
        "time": {"horizon": 2.0},
    }
    out = ductjax.run_study(cfg, out=d / "s.h5", progress=False)
    return cfg, out


def test_results_file_has_the_spec_layout(finished):
    cfg, out = finished
    with h5py.File(out, "r") as f:
        for a in (
            "schema",
            "ductjax_version",
            "jax_version",
            "created",
            "config",
            "seed",
            "n_samples",
            "dtype",
            "backend",
            "devices",
            "wall_time_s",
        ):
            assert a in f.attrs, a
        assert f.attrs["schema"] == "ductjax-study/2" and f.attrs["n_samples"] == 10
        K = 2.0 / 0.01 / 5
        for c in ductjax.load_study(cfg).study.controllers:
            for s in SIGNAL_NAMES:
                assert f[f"nominal/{c}/{s}"].shape == (K,)
                assert f[f"traces/{c}/{s}"].shape == (3, K)
            for m in METRIC_NAMES:
                assert f[f"metrics/{c}/{m}"].shape == (10,)
                assert m in f[f"nominal/{c}"].attrs
            assert f[f"metrics/{c}/status"].dtype == np.int8
            assert f[f"errors/{c}/e_pos"].shape == (10, K)
            assert f[f"errors/{c}/e_pos"].dtype == np.float32
            g = f[f"summary/{c}/pos_rms"]
            for a in ("mean", "std", "p05", "p50", "p95", "ci95_lo", "ci95_hi", "n_ok"):
                assert a in g.attrs, a
        for a in ("mean", "ci95_lo", "ci95_hi", "win_rate"):
            assert a in f["summary/paired/backstepping_ipd/pos_rms"].attrs
        assert f["summary/paired"].attrs["baseline"] == "backstepping"
        assert f.attrs["schema"] == "ductjax-study/2"
        assert list(f.attrs["controllers"]) == ["backstepping", "backstepping_ipd"]
        for p in (
            "cm_offset",
            "arm_length",
            "arm_frequency",
            "arm_phase",
            "mu_x",
            "mu_y",
            "pressing_force",
        ):
            ds = f[f"samples/{p}"]
            assert ds.shape == (10,) and "units" in ds.attrs and "distribution" in ds.attrs
    assert not Path(str(out) + ".partial").exists()


def test_open_results_round_trip(finished):
    cfg, out = finished
    r = ductjax.open_results(out)
    assert r.config == ductjax.load_study(cfg)
    pos = r.metrics["backstepping"]["pos_rms"]
    assert r.summary["backstepping"]["pos_rms"]["mean"] == pytest.approx(pos.mean())
    d = pos - r.metrics["backstepping_ipd"]["pos_rms"]
    assert r.paired["backstepping_ipd"]["pos_rms"]["win_rate"] == pytest.approx(np.mean(d > 0))
    # e_pos in /errors is the metric's integrand at the kept steps, so per sample its max
    # is at most pos_max; /errors is float32, whose rounding may lift it by <= 2^-24 relative
    for c in r.config.controller_names:
        kept_max = r.errors[c].max(axis=1).astype(np.float64)
        pos_max = r.metrics[c]["pos_max"]
        assert kept_max.shape == pos_max.shape == (10,)
        assert np.all(kept_max <= pos_max * (1 + 2.0**-24)), (c, kept_max - pos_max)
        assert np.all(kept_max > 0.5 * pos_max)  # the kept steps see most of the error
    np.testing.assert_allclose(
        r.errors["backstepping"][:3],
        np.hypot(r.traces["backstepping"]["ex"], r.traces["backstepping"]["ey"]),
        rtol=1e-6,
    )


def test_finished_file_is_not_overwritten(finished, tmp_path):
    cfg, out = finished
    before = out.read_bytes()
    with pytest.raises(StudyError, match="--overwrite"):
        ductjax.run_study(cfg, out=out, progress=False)
    assert out.read_bytes() == before


def test_partial_from_another_configuration_is_refused(tmp_path):
    a = ductjax.load_study({"study": {"n_samples": 4}, "time": {"horizon": 1.0}})
    b = ductjax.load_study(
        {"study": {"n_samples": 4}, "time": {"horizon": 1.0}, "gains": {"k1": 5.0}}
    )
    out = tmp_path / "x.h5"
    store.PartialStore(out).open(a)
    with pytest.raises(StudyError, match="different configuration"):
        ductjax.run_study(b, out=out, progress=False)
    study = tmp_path / "b.toml"
    study.write_text(
        _toml({"study": {"n_samples": 4}, "time": {"horizon": 1.0}, "gains": {"k1": 5.0}})
    )
    r = _cli("run", str(study), "--out", str(out), "--no-report")
    assert r.returncode == 2 and "different configuration" in r.stderr
    assert not out.exists()


def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path):
    cfg = {
        "study": {"name": "k", "n_samples": 48, "chunk_size": 8, "trace_samples": 2},
        "time": {"horizon": 4.0},
    }
    study = tmp_path / "k.toml"
    study.write_text(_toml(cfg))
    out = tmp_path / "k.h5"
    partial = Path(str(out) + ".partial")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "ductjax", "run", str(study), "--out", str(out), "--no-report"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            chunks = sorted(partial.glob("chunk_*.h5")) if partial.exists() else []
            for c in chunks:  # every committed piece opens
                with h5py.File(c, "r") as f:
                    assert "metrics" in f
            assert not out.exists()
            if len(chunks) >= 2:
                break
            time.sleep(0.05)
        else:
            pytest.fail("no chunk was committed in time")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    n_done = len(list(partial.glob("chunk_*.h5")))
    assert 2 <= n_done < 6, n_done  # killed mid-study
    assert not out.exists()

    r = _cli("run", str(study), "--out", str(out), "--no-report")
    assert r.returncode == 0, r.stderr
    resumed = ductjax.open_results(out)
    clean = ductjax.open_results(ductjax.run_study(cfg, out=tmp_path / "clean.h5", progress=False))
    for c in clean.config.study.controllers:
        for m in METRIC_NAMES:
            np.testing.assert_array_equal(resumed.metrics[c][m], clean.metrics[c][m])
        np.testing.assert_array_equal(resumed.errors[c], clean.errors[c])
    for p in clean.samples:
        np.testing.assert_array_equal(resumed.samples[p], clean.samples[p])


def test_killed_overwrite_leaves_the_old_file_intact(finished, tmp_path):
    cfg, src = finished
    out = tmp_path / "s.h5"
    out.write_bytes(src.read_bytes())
    longer = cfg | {"study": cfg["study"] | {"n_samples": 40}, "time": {"horizon": 4.0}}
    study = tmp_path / "s.toml"
    study.write_text(_toml(longer))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ductjax",
            "run",
            str(study),
            "--out",
            str(out),
            "--overwrite",
            "--no-report",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    partial = Path(str(out) + ".partial")
    deadline = time.time() + 300
    while time.time() < deadline and not list(partial.glob("chunk_*.h5")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ductjax.open_results(out).attrs["n_samples"] == 10  # still the old, whole file


def test_bad_study_exits_2_and_writes_nothing(tmp_path, capsys):
    """Each bad file through ``main`` here (what ``python -m ductjax`` returns as its exit
    status), and the first one through a real process of each command too."""
    from ductjax.commands import main

    for i, (body, key) in enumerate(
        [
            ("[platform]\nmass = -1\n", "mass"),
            ("[study]\nn_sample = 3\n", "n_sample"),
            ('[gains]\nk1 = "nine"\n', "k1"),
            ("[uncertainty]\nmu_y = { uniform = [0.7, 0.3] }\n", "mu_y"),
            ("[time]\ncontrol_dt = 0\n", "control_dt"),
            ('[study]\ncontrollers = ["pid"]\n', "controllers"),
            ('[reference]\nkind = "spiral"\n', "kind"),
            ("not toml ===\n", "TOML"),
        ]
    ):
        study = tmp_path / "bad.toml"
        study.write_text(body)
        for cmd in ("simulate", "run"):
            out = tmp_path / cmd / "bad.h5"
            if i == 0:
                r = _cli(cmd, str(study), "--out", str(out))
                code, err = r.returncode, r.stderr
            else:
                capsys.readouterr()
                code = main([cmd, str(study), "--out", str(out)])
                err = capsys.readouterr().err
            assert code == 2, (body, err)
            assert key in err and len(err.strip().splitlines()) == 1, err
            assert not out.parent.exists()


def test_bootstrap_ci_covers_the_mean_of_a_known_distribution():
    """Over repeated samples of Exp(mean 2), the 95% CI covers 2 about 95% of the time, and
    is about 3.9 standard errors wide."""
    rng = np.random.default_rng(0)
    hits, widths = 0, []
    for i in range(200):
        x = rng.exponential(2.0, size=200)
        lo, hi = stats.bootstrap_mean_ci(x, np.random.default_rng(i), n_boot=500)
        assert lo < x.mean() < hi
        hits += lo < 2.0 < hi
        widths.append(hi - lo)
    assert 0.88 <= hits / 200 <= 0.99, hits
    se = 2.0 / np.sqrt(200)
    assert 3.5 * se < np.mean(widths) < 4.3 * se


@pytest.mark.slow
def test_bootstrap_ci_coverage_is_near_95_percent():
    rng = np.random.default_rng(2)
    hits = 0
    for i in range(2000):
        x = rng.exponential(2.0, size=400)
        lo, hi = stats.bootstrap_mean_ci(x, np.random.default_rng(i), n_boot=1000)
        hits += lo < 2.0 < hi
    assert 0.93 < hits / 2000 < 0.965


def test_paired_difference_and_summary_exclude_failed_samples():
    a = np.array([3.0, 2.0, 5.0, 1.0])
    b = np.array([1.0, 2.5, np.nan, 0.5])
    ok = np.array([True, True, False, True])
    p = stats.paired_difference(a, b, ok, rng=np.random.default_rng(0))
    assert p["n_ok"] == 3 and p["win_rate"] == pytest.approx(2 / 3)
    assert p["mean"] == pytest.approx((2.0 - 0.5 + 0.5) / 3)
    s = stats.summarize(b, ok, np.random.default_rng(0))
    assert s["n_ok"] == 3 and s["mean"] == pytest.approx(4.0 / 3)


def test_todo_ranges_resume_around_committed_chunks():
    from ductjax.analysis.study import todo_ranges

    assert todo_ranges([], 10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert todo_ranges([(0, 4), (8, 10)], 10, 3) == [(4, 7), (7, 8)]
    assert todo_ranges([(0, 10)], 10, 4) == []


def test_overwrite_resumes_a_partial_study_of_the_same_configuration(tmp_path):
    """Rerunning a killed ``run --overwrite`` (the README's main job) resumes: a committed
    chunk of the same configuration is kept, not recomputed."""
    cfg = {
        "study": {"n_samples": 16, "chunk_size": 8, "trace_samples": 0},
        "time": {"horizon": 1.0},
    }
    out = tmp_path / "o.h5"
    ductjax.run_study(cfg, out=out, progress=False)
    partial = store.PartialStore(out)
    config = ductjax.load_study(cfg)
    partial.open(config)
    fake = {
        c: {k: np.full(8, 7.0) if k != "status" else np.zeros(8, np.int8) for k in METRIC_NAMES}
        for c in config.study.controllers
    }
    partial.save_chunk(
        0,
        8,
        ductjax.engine.montecarlo.draw_samples(config, np.arange(8)),
        metrics=fake,
        errors={c: np.zeros((8, 10), np.float32) for c in config.study.controllers},
    )
    ductjax.run_study(cfg, out=out, overwrite=True, progress=False)
    r = ductjax.open_results(out)
    # the committed (marked) chunk was resumed, the rest computed
    assert np.all(r.metrics["backstepping"]["pos_rms"][:8] == 7.0)
    assert np.all(r.metrics["backstepping"]["pos_rms"][8:] < 1.0)


def test_a_partial_directory_without_its_stamp_is_started_afresh(tmp_path):
    out = tmp_path / "s.h5"
    d = store.PartialStore(out).dir
    d.mkdir()
    (d / "junk.h5.tmp-1").write_text("x")
    ductjax.run_study(
        {"study": {"n_samples": 8, "trace_samples": 0}, "time": {"horizon": 1.0}},
        out=out,
        progress=False,
    )
    assert ductjax.open_results(out).attrs["n_samples"] == 8


@pytest.mark.parametrize(
    "n, chunk, stop_when, own_batch",
    [
        (10, 8, None, False),  # 2 samples + nominal + 3 traces fit the last chunk's padding
        (16, 8, None, True),  # the last chunk is full: they run first, in a batch of their own
        # they would fit the last chunk, but the study stops after its first: they run after
        (36, 8, {"metric": "pos_rms", "ci_halfwidth": 10.0}, True),
    ],
)
def test_nominal_and_traces_are_the_same_wherever_they_run(
    tmp_path, monkeypatch, n, chunk, stop_when, own_batch
):
    from ductjax.engine import montecarlo as mc

    study = {
        "study": {"name": "s", "n_samples": n, "chunk_size": chunk, "trace_samples": 3},
        "time": {"horizon": 0.5, "control_dt": 0.02, "substeps": 2},
    }
    if stop_when is not None:
        study["study"]["stop_when"] = stop_when
    batches, own = [], mc.run_nominal_and_traces
    monkeypatch.setattr(
        mc, "run_nominal_and_traces", lambda *a, **k: batches.append(1) or own(*a, **k)
    )
    res = ductjax.open_results(ductjax.run_study(study, out=tmp_path / "s.h5", progress=False))
    assert len(batches) == int(own_batch)
    assert (res.attrs.get("stop_reason") is not None) == (stop_when is not None)
    # References that share no code with the study's batches: the nominal run built by hand
    # (the nominal plant, the reserved key), the traces and samples through run_samples.
    config = ductjax.load_study(study)
    key = mc.sample_keys(config.study.seed, np.array([mc.NOMINAL_INDEX], np.uint32))[1]
    plant = {u.name: np.array([getattr(config.plant, u.name)]) for u in config.uncertainty}
    n_used = len(res.metrics["backstepping"]["status"])
    assert n_used == (8 if stop_when else n)
    for c in config.controller_names:
        m, (signals, _) = mc.evaluate(
            config, c, plant, disturbance_keys=key, batch_like=chunk, observe=mc._signals_and_e_pos
        )
        traces = mc.run_traces(config, c, np.arange(3), batch_like=chunk)
        for k, v in zip(SIGNAL_NAMES, signals):
            np.testing.assert_array_equal(res.nominal[c]["signals"][k], v[0], err_msg=k)
            np.testing.assert_array_equal(res.traces[c][k], traces[k], err_msg=k)
        for k, v in zip(METRIC_NAMES, m):
            np.testing.assert_array_equal(res.nominal[c]["metrics"][k], v[0], err_msg=k)
        ref, _ = mc.run_samples(config, c, np.arange(n_used), batch_like=chunk)
        for k in METRIC_NAMES:
            np.testing.assert_array_equal(res.metrics[c][k], ref[k], err_msg=k)


def test_a_kill_before_the_carried_nominal_is_saved_resumes_to_the_same_file(tmp_path):
    """The last chunk is committed, then the process dies before /nominal and /traces are:
    the resumed run computes them in a batch of their own, and the file is bitwise the one
    an uninterrupted run writes."""
    study = {
        "study": {"name": "s", "n_samples": 10, "chunk_size": 8, "trace_samples": 3},
        "time": {"horizon": 0.5, "control_dt": 0.02, "substeps": 2},
    }
    whole = ductjax.run_study(study, out=tmp_path / "whole.h5", progress=False)

    def die(self, *a, **k):
        raise KeyboardInterrupt  # as a kill would, after save_chunk and before the save

    out = tmp_path / "resumed.h5"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(store.PartialStore, "save_nominal", die)
        with pytest.raises(KeyboardInterrupt):
            ductjax.run_study(study, out=out, progress=False)
    assert not out.exists()
    ductjax.run_study(study, out=out, progress=False)
    a, b = ductjax.open_results(whole), ductjax.open_results(out)
    for c in a.controllers:
        for k in SIGNAL_NAMES:
            np.testing.assert_array_equal(a.nominal[c]["signals"][k], b.nominal[c]["signals"][k])
            np.testing.assert_array_equal(a.traces[c][k], b.traces[c][k])
        for k in METRIC_NAMES:
            np.testing.assert_array_equal(a.metrics[c][k], b.metrics[c][k])


def test_a_kill_after_the_file_is_written_names_the_leftover_partial(tmp_path):
    """The results file is complete, then the process dies before the partial folder is
    removed: a plain rerun refuses in one line that names the leftover folder, and
    --overwrite writes the same metrics and clears it."""
    study = {
        "study": {"name": "s", "n_samples": 8, "chunk_size": 8, "trace_samples": 1},
        "time": {"horizon": 0.5, "control_dt": 0.02, "substeps": 2},
    }
    out = tmp_path / "s.h5"

    def die(self, *a, **k):
        raise KeyboardInterrupt

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(store.PartialStore, "remove", die)
        with pytest.raises(KeyboardInterrupt):
            ductjax.run_study(study, out=out, progress=False)
    left = tmp_path / "s.h5.partial"
    assert out.exists() and left.exists()
    first = ductjax.open_results(out)
    with pytest.raises(StudyError, match=r"already exists; use --overwrite .*s\.h5\.partial/"):
        ductjax.run_study(study, out=out, progress=False)
    ductjax.run_study(study, out=out, overwrite=True, progress=False)
    assert not left.exists()
    again = ductjax.open_results(out)
    for c in first.controllers:
        for k in METRIC_NAMES:
            np.testing.assert_array_equal(again.metrics[c][k], first.metrics[c][k])
