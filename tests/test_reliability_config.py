"""Study input a hostile but fair user can give: unreadable files, absurd sizes, degenerate
values and distributions whose draws break a parameter's bound. Each is refused before anything
runs, with one line naming the key, and exit status 2; none runs into NaN or a traceback."""

import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ductjax
from ductjax import commands, load_study
from ductjax.analysis import study
from ductjax.base import stats
from ductjax.engine import budget
from ductjax.engine import montecarlo as mc
from ductjax.model.config import _SECTIONS, MAX_SAMPLES, StudyConfig, StudyError
from ductjax.model.metrics import METRIC_NAMES, STATUS_OK
from ductjax.model.params import STREAM_ORDER
from ductjax.model.rollout import SIGNAL_NAMES

ROOT = Path(__file__).resolve().parents[1]


def _main(capsys, *argv) -> tuple[int, str]:
    """``ductjax *argv`` in this process: (exit status, stderr). An exception that is not a
    one-line error propagates and fails the test."""
    code = commands.main([str(a) for a in argv])
    return code, capsys.readouterr().err


def _one_line_error(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ductjax: error: "), err
    for w in words:
        assert w in lines[0], (w, err)


# ----------------------------------------------------------------------------------------
# The study file itself


@pytest.mark.parametrize(
    "case",
    [
        "directory",
        "binary",
        "latin-1",
        "tiny dt",
        "NUL name",
        "long name",
        "period 0",
        "one period",
        "two periods",
    ],
)
@pytest.mark.parametrize("command", ["run", "simulate"])
def test_bad_study_files_are_one_line_and_exit_2(tmp_path, capsys, case, command):
    f = tmp_path / "s.toml"
    want = {
        "directory": (None, "is a directory"),
        "binary": (b"\x00\x01\xff\xfe\x89HDF\r\n", "not a UTF-8"),
        "latin-1": ('[study]\nname = "caf\xe9"\n'.encode("latin-1"), "not a UTF-8"),
        "tiny dt": (b"[time]\ncontrol_dt = 5e-324\n", "[time] control_dt"),
        "NUL name": (b'[study]\nname = "a\\u0000b"\n', "[study] name"),
        "long name": (f'[study]\nname = "{"n" * 300}"\n'.encode(), "[study] name"),
        "period 0": (b"[reference]\nperiod = 0.0\n", "[reference] period"),
        "one period": (b"[time]\nhorizon = 0.01\n", "[time] horizon"),
        "two periods": (b"[time]\nhorizon = 0.02\n", "[time] horizon"),
    }
    data, words = want[case]
    if data is None:
        f.mkdir()
    else:
        f.write_bytes(data)
    out = tmp_path / "out" / "r.h5"
    code, err = _main(capsys, command, f, "--out", out)
    _one_line_error(code, err, words)
    assert not out.parent.exists()


def test_a_utf8_byte_order_mark_is_accepted(tmp_path):
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf[study]\nn_samples = 7\n")
    assert load_study(f).study.n_samples == 7


def test_a_horizon_of_three_periods_defines_every_metric():
    """The shortest horizon allowed: pos_ss's window t >= 2T/3 holds k = 2."""
    cfg = load_study({"time": {"horizon": 0.03, "substeps": 1}, "study": {"n_samples": 8}})
    m, _ = mc.run_samples(cfg, "backstepping_ipd", np.arange(8))
    assert np.all(m["status"] == STATUS_OK)
    for name in METRIC_NAMES:
        assert np.all(np.isfinite(m[name])), name


# ----------------------------------------------------------------------------------------
# Sizes


def test_n_samples_stays_within_the_sample_indices():
    """Sample 2^32 would fold in as 0 and repeat sample 0's draws; 2^32 - 1 is the nominal's."""
    assert MAX_SAMPLES == 2**32 - 1
    for n in (2**32, 2**32 + 1, 10**12):
        with pytest.raises(StudyError, match=r"n_samples: at most 2\^32 - 1.*32-bit"):
            load_study({"study": {"n_samples": n}})
        with pytest.raises(StudyError, match="n_samples"):
            study.run_study({"study": {"n_samples": n}})
    assert load_study({"study": {"n_samples": 2**32 - 1}}).study.n_samples == 2**32 - 1


def test_tuning_samples_stay_within_the_sample_indices(tmp_path):
    """tune uses samples 0 .. n_train + n_heldout - 1: past 2^32 - 1 they would repeat
    samples, and a huge count crashed allocating its indices; now one line and exit 2."""
    for t in ({"n_train": 99999999999}, {"n_heldout": 2**32 - 1}):
        with pytest.raises(StudyError, match=r"n_train \+ n_heldout: at most 2\^32 - 1"):
            load_study({"tuning": t})
    ok = {"n_train": 2**32 - 3, "n_heldout": 2}
    assert load_study({"tuning": ok}).tuning.n_train == 2**32 - 3
    f = tmp_path / "s.toml"
    f.write_text("[study]\nn_samples = 7\n[tuning]\nn_train = 99999999999\n")
    r = subprocess.run(
        [sys.executable, "-m", "ductjax", "tune", str(f), "--out", str(tmp_path / "x.h5")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and "n_train + n_heldout" in r.stderr, r.stderr


@pytest.mark.parametrize(
    "section, key, value, words, commands",
    [
        ("study", "n_samples", 2**32 - 1, "RK4 steps", ("run",)),
        ("study", "n_samples", 10**9, "n_samples", ("run",)),
        ("time", "control_dt", 1e-9, "control_dt", ("run", "simulate")),
        ("time", "substeps", 10**8, "substeps", ("run",)),
        ("time", "horizon", 1e6, "[time] horizon", ("run", "simulate")),
    ],
)
def test_studies_that_cannot_fit_are_refused_before_anything_runs(
    tmp_path, capsys, monkeypatch, section, key, value, words, commands
):
    monkeypatch.setattr(mc, "evaluate", _must_not_run)
    monkeypatch.setattr(budget, "total_memory", lambda: 8 * 10**9)  # an 8 GB machine
    cfg = load_study({section: {key: value}})
    out = tmp_path / "out" / "r.h5"
    with pytest.raises(StudyError, match="estimated|RK4 steps"):
        study.run_study(cfg, out)
    assert not out.parent.exists()
    f = tmp_path / "s.toml"
    f.write_text(f"[{section}]\n{key} = {value!r}\n")
    for command in commands:
        code, err = _main(capsys, command, f, "--out", out)
        _one_line_error(code, err, words, "--force")
    assert not out.parent.exists()


def _must_not_run(*args, **kwargs):
    raise AssertionError("the study ran")


def test_the_estimate_counts_steps_and_memory():
    cfg = load_study(
        {
            "study": {"n_samples": 1000, "chunk_size": 100, "trace_samples": 4, "trace_every": 10},
            "time": {"horizon": 10.0},
        }
    )
    e = budget.estimate(cfg)
    assert e.steps == (1000 + 4 + 1) * 2 * 1000 * 10
    k = 100  # kept steps
    # metrics + drawn values + index, and a copy
    assert e.memory["stored metrics"] == 2 * 1000 * (2 * 11 * 8 + 8 * (7 + 1))
    signals = len(SIGNAL_NAMES) * k * 8  # every row's recorded signals, float64
    assert e.memory["one chunk"] == 2 * 2 * 104 * (signals + 4 * k + 11 * 8)
    assert e.disk >= 2 * 1000 * 2 * 4 * k  # errors, twice while assembling
    assert 0 < budget.total_memory() < 2**50
    huge = load_study({"time": {"substeps": 10**8}})
    assert budget.check(huge, force=True).seconds > budget.MAX_SECONDS


def test_stage_times_of_many_substeps_are_counted(tmp_path, capsys, monkeypatch):
    """[time] substeps = 10^8 on a 2 s, 16-sample study passed the estimate (1.5 days of
    steps, a few MB of arrays), then XLA asked for 59.2 GB in one device call of 24 rows (the
    nominal runs and traces) and died with RESOURCE_EXHAUSTED: the CM shift at the 2 x 10^8 + 1
    stage times of a control period, 24.7 bytes per substep per row."""
    monkeypatch.setattr(mc, "evaluate", _must_not_run)
    study = {"study": {"n_samples": 16}, "time": {"horizon": 2.0, "substeps": 10**8}}
    e = budget.estimate(load_study(study))
    assert e.seconds < budget.MAX_SECONDS  # the run time alone let it through
    # 2 devices each run one device call of 32 rows (mc.piece_size(17, 2, 2)) at once
    assert mc.piece_size(16 + 1, 2, 2) == 32
    assert e.memory["stage times"] == 2 * 32 * 25 * 10**8
    f = tmp_path / "s.toml"
    f.write_text("[study]\nn_samples = 16\n[time]\nhorizon = 2.0\nsubsteps = 100000000\n")
    code, err = _main(capsys, "run", f, "--out", tmp_path / "r.h5")
    _one_line_error(code, err, "[time] substeps", "stage times: 160 GB", "--force")
    # a study of the usual size is as it was: its stage times are a few hundred kB
    assert budget.estimate(load_study({})).memory["stage times"] < 10**6


def test_the_budget_knows_the_analysis_sizes():
    from ductjax.analysis import gsa, sensitivity, tuning, worstcase

    assert budget._PIECES == {"sensitivity": sensitivity.PIECE, "tune": tuning.TRAIN_PIECE}
    assert budget._MARGIN_SEARCHES == 1 + math.ceil(math.log2(1 / worstcase.ALPHA_TOL))
    assert budget._GSA_RESAMPLES == gsa.NUM_RESAMPLES
    assert budget.GRADIENT_COST == worstcase.GRADIENT_COST


@pytest.mark.parametrize(
    "command, section, key, value, flags, words",
    [
        # aborted inside XLA (exit 134), a RESOURCE_EXHAUSTED traceback, numpy's
        # _ArrayMemoryError of 7.11 PiB, 5.09 TiB: before, each ran until it died
        ("worst-case", "worst_case", "n_starts", 10**12, (), "n_starts"),
        ("worst-case", "worst_case", "n_disturbances", 10**12, (), "n_disturbances"),
        ("worst-case", "worst_case", "steps", 10**15, (), "steps"),
        ("rare", "rare", "n_per_level", 10**11, (), "n_per_level"),
        ("margin", "worst_case", "margin_starts", 10**12, (), "margin_starts"),
        ("margin", "worst_case", "n_starts", 10**12, (), "n_starts"),
        ("tune", "tuning", "n_train", 10**9, (), "n_train"),
        ("sensitivity", "study", "n_samples", 2**32 - 1, (), "n_samples"),
        ("sensitivity", "time", "substeps", 2 * 10**5, (), "substeps"),  # the tapes: memory
        ("gsa", "study", "n_samples", 16, ("--n-base", 2**40), "--n-base"),
    ],
)
def test_analyses_that_cannot_fit_are_refused_before_anything_runs(
    tmp_path, capsys, monkeypatch, command, section, key, value, flags, words
):
    from ductjax.engine import autodiff, programs

    for mod, fn in [
        (mc, "evaluate"),
        (autodiff, "batch_metrics"),
        (autodiff, "batch_pullback"),
        (programs, "compile_ahead"),
    ]:
        monkeypatch.setattr(mod, fn, _must_not_run)
    monkeypatch.setattr(budget, "total_memory", lambda: 8 * 10**9)  # an 8 GB machine
    f = tmp_path / "s.toml"
    table = {
        "study": {"n_samples": 64},
        "time": {"horizon": 2.0},
        "requirements": {"pos_max": 0.05},
    }
    table.setdefault(section, {})[key] = value
    f.write_text(
        "".join(
            f"[{k}]\n" + "".join(f"{a} = {v!r}\n" for a, v in t.items()) for k, t in table.items()
        )
    )
    out = tmp_path / "r.h5"
    code, err = _main(capsys, command, f, "--out", out, *flags)
    _one_line_error(code, err, words, "--force")
    assert not out.exists()
    # --force skips the check (the estimate is still made)
    args = commands.build_parser().parse_args([command, str(f), "--force", *map(str, flags)])
    assert budget.check_command(load_study(f), args).steps > 0


@pytest.mark.parametrize("command", ["sensitivity", "tune", "gsa", "worst-case", "margin", "rare"])
def test_the_analyses_of_a_paper_size_study_pass_the_check(monkeypatch, command):
    """The defaults (1000 samples of 60 s, the default [tuning], [worst_case], [rare] and
    --n-base) on an 8 GB machine: no analysis is refused, and each estimate is plausible."""
    monkeypatch.setattr(budget, "total_memory", lambda: 8 * 10**9)
    f = ROOT / "studies" / "paper_mc.toml"
    args = commands.build_parser().parse_args([command, str(f)])
    e = budget.check_command(load_study(f), args)
    assert 10**6 < e.memory_total < 8 * 10**9 and 0 < e.seconds < budget.MAX_SECONDS


def test_running_out_of_memory_in_xla_is_one_line(tmp_path, capsys, monkeypatch):
    """Whatever runs out of memory after the estimate let it start (XLA's RESOURCE_EXHAUSTED,
    numpy's MemoryError) is one line naming the size keys, the estimate and --force."""
    import jax

    from ductjax.commands import run, worst_case

    f = tmp_path / "s.toml"
    f.write_text("[study]\nn_samples = 16\n[time]\nhorizon = 2.0\n")
    oom = jax.errors.JaxRuntimeError(
        "RESOURCE_EXHAUSTED: Out of memory allocating 59200039504 bytes."
    )

    def raise_(exc):
        def main(args):
            raise exc

        return main

    for module, cmd, exc, words in [
        (run, "run", oom, ("59200039504 bytes", "[study] chunk_size", "an estimated")),
        (worst_case, "worst-case", MemoryError("Unable to allocate 7.11 PiB"), ("7.11 PiB",)),
    ]:
        monkeypatch.setattr(module, "main", raise_(exc))
        code, err = _main(capsys, cmd, f, "--out", tmp_path / "r.h5")
        _one_line_error(code, err, "ran out of memory", "--force", *words)
    code, err = _main(capsys, "run", f, "--force", "--out", tmp_path / "r.h5")
    _one_line_error(code, err, "--force skipped the size check")
    monkeypatch.setattr(run, "main", raise_(RuntimeError("a bug")))
    with pytest.raises(RuntimeError, match="a bug"):  # any other error is no such line
        commands.main(["run", str(f)])


def test_run_judges_the_study_once(tmp_path, capsys, monkeypatch):
    """`ductjax run` checks the size before any process connects, and run_study, given
    force, does not check it again."""
    judged = []
    real = budget.estimate
    monkeypatch.setattr(budget, "estimate", lambda *a, **k: judged.append(a) or real(*a, **k))
    monkeypatch.setattr(mc, "evaluate", _must_not_run)
    f = tmp_path / "s.toml"
    f.write_text('[study]\nname = "once"\n')
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # the results file's folder is a file: run stops at its lock
    code, err = _main(capsys, "run", f, "--out", blocker / "x.h5", "--no-report")
    _one_line_error(code, err, "cannot write")
    assert len(judged) == 1


def test_force_runs_a_study_over_the_limits(monkeypatch, tmp_path):
    monkeypatch.setattr(budget, "MAX_SECONDS", 1e-9)
    cfg = load_study(
        {
            "study": {
                "n_samples": 8,
                "chunk_size": 8,
                "trace_samples": 0,
                "controllers": ["backstepping"],
            },
            "time": {"horizon": 0.05, "substeps": 1},
        }
    )
    with pytest.raises(StudyError, match="--force"):
        study.run_study(cfg, tmp_path / "a.h5", progress=False)
    assert not list(tmp_path.iterdir())
    path = study.run_study(cfg, tmp_path / "a.h5", progress=False, force=True)
    assert ductjax.open_results(path).metrics["backstepping"]["status"].shape == (8,)


def test_a_chunk_is_never_padded_past_the_study(monkeypatch):
    """chunk_size = 1e9 with 16 samples: the device batch is the 16 samples, not 1e9."""
    seen = []

    def record(config, controllers, indices, pad_to=0, batch_like=0, n_trace=None):
        seen.append((len(indices), max(pad_to, batch_like)))
        return {}, None

    monkeypatch.setattr(mc, "run_chunk", record)
    cfg = load_study({"study": {"n_samples": 16, "chunk_size": 10**9}})
    study._chunk_results(cfg, 0, 16)
    assert seen and all(pad_to <= 16 for _, pad_to in seen), seen


def test_chunks_are_streamed_not_listed():
    """The chunk list of 2^32 - 1 samples is not built: the gaps are one range."""
    gaps = study.missing_ranges([(0, 256), (512, 768)], MAX_SAMPLES)
    assert gaps == [(256, 512), (768, MAX_SAMPLES)]
    it = study.iter_chunks(gaps, 256)
    assert next(it) == (256, 512) and next(it) == (768, 1024)
    assert study.todo_ranges([(0, 4), (8, 10)], 10, 3) == [(4, 7), (7, 8)]


@pytest.mark.slow
def test_padding_leaves_the_metrics_bitwise_unchanged():
    """The chunk that is no longer padded to chunk_size gives the same bits as the padded one
    (the results of existing studies do not change)."""
    cfg = load_study({"study": {"n_samples": 16, "chunk_size": 10**9}, "time": {"horizon": 0.5}})
    small, _ = study._chunk_results(cfg, 0, 16)
    for c in cfg.study.controllers:
        ref, e = mc.run_samples(cfg, c, np.arange(16), pad_to=256)
        for m in METRIC_NAMES:
            np.testing.assert_array_equal(small[c][0][m], ref[m], err_msg=m)
        np.testing.assert_array_equal(small[c][1], e)


# ----------------------------------------------------------------------------------------
# Distributions: the bound holds on every value a distribution can draw


@pytest.mark.parametrize(
    "uncertainty, words",
    [
        ({"mass": {"normal": [1.0, 5.0]}}, "mass: normal(1.0, 5.0) draws values on the whole"),
        ({"mu_y": {"normal": [0.5, 0.1]}}, "mu_y must be >= 0"),
        ({"mu_x": {"uniform": [-0.1, 0.1]}}, "can draw -0.1"),
        ({"cm_offset": {"uniform": [-0.2, 0.2]}}, "half the smallest track"),
        ({"cm_offset": {"normal": [0.0, 0.01]}}, "half the smallest track"),
        (
            {"cm_offset": {"uniform": [0.0, 0.05]}, "track": {"uniform": [0.08, 0.3]}},
            "half the smallest track (0.04 m)",
        ),
        ({"mass": {"truncated_normal": [8.0, 1.0, -1.0, 9.0]}}, "can draw -1.0"),
        ({"mass": {"truncated_normal": [8.0, 0.0, 7.0, 9.0]}}, "std > 0"),
        ({"mass": {"truncated_normal": [8.0, 1.0, 9.0, 7.0]}}, "lo < hi"),
        ({"mass": {"truncated_normal": [0.0, 1.0, 50.0, 51.0]}}, "too far in the tail"),
        ({"mass": {"truncated_normal": [8.0, 1.0, 7.0]}}, "[mean, std, lo, hi]"),
    ],
)
def test_distributions_that_can_break_a_bound_are_refused(uncertainty, words):
    with pytest.raises(StudyError) as info:
        load_study({"uncertainty": uncertainty})
    assert words in str(info.value)
    assert "\n" not in str(info.value)


def test_distributions_within_their_bounds_are_accepted():
    cfg = load_study(
        {
            "uncertainty": {
                "arm_phase": {"normal": [0.0, 1.0]},
                "mass": {"normal": [7.0, 0.0]},
                "cm_offset": {"truncated_normal": [0.0, 0.05, -0.1, 0.1]},
            }
        }
    )
    assert {u.name: u.support() for u in cfg.uncertainty} == {
        "mass": (7.0, 7.0),
        "arm_phase": (-math.inf, math.inf),
        "cm_offset": (-0.1, 0.1),
    }
    assert load_study(ductjax.model.config.tomllib.loads(cfg.to_toml())) == cfg


@pytest.mark.parametrize(
    "mean, sd, lo, hi",
    [(8.0, 0.5, 7.0, 9.0), (1.0, 5.0, 0.1, 20.0), (0.0, 1.0, 3.0, 4.0), (0.0, 1.0, -6.0, -5.0)],
)
def test_truncated_normal_draws_follow_scipy_truncnorm(mean, sd, lo, hi):
    n = 4000
    tn = load_study({"uncertainty": {"arm_phase": {"truncated_normal": [mean, sd, lo, hi]}}})
    x = mc.draw_samples(tn, np.arange(n))["arm_phase"]
    a, b = (lo - mean) / sd, (hi - mean) / sd
    dist = scipy.stats.truncnorm(a, b, loc=mean, scale=sd)
    assert x.min() >= lo and x.max() <= hi
    assert scipy.stats.kstest(x, dist.cdf).pvalue > 1e-3
    # The inverse CDF of the uniforms of the same stream (docs/model.md §8).
    uni = load_study({"uncertainty": {"arm_phase": {"uniform": [0.0, 1.0]}}})
    u = mc.draw_samples(uni, np.arange(n))["arm_phase"]
    np.testing.assert_allclose(x, dist.ppf(u), rtol=1e-9, atol=1e-12 * sd)


def test_uniform_and_normal_draws_are_unchanged():
    """The streams of existing studies: a uniform is lo + (hi - lo) U, a normal mean + std Z,
    with U and Z drawn by jax.random from fold_in(plant_key, j)."""
    import jax

    cfg = load_study(
        {"uncertainty": {"mu_x": {"uniform": [0.05, 0.15]}, "arm_phase": {"normal": [1.0, 2.0]}}}
    )
    d = mc.draw_samples(cfg, np.arange(5))
    pk, _ = mc.sample_keys(0, np.arange(5))
    j_mu, j_phase = STREAM_ORDER.index("mu_x"), 12
    assert STREAM_ORDER[j_phase] == "arm_phase"
    for i in range(5):
        u = jax.random.uniform(jax.random.fold_in(pk[i], j_mu), (), np.float64)
        z = jax.random.normal(jax.random.fold_in(pk[i], j_phase), (), np.float64)
        # (to the last bit that XLA's fused multiply-add may round differently)
        np.testing.assert_allclose(d["mu_x"][i], 0.05 + (0.15 - 0.05) * float(u), rtol=2e-16)
        np.testing.assert_allclose(d["arm_phase"][i], 1.0 + 2.0 * float(z), rtol=4e-16)


# ----------------------------------------------------------------------------------------
# A sample that is not ok poisons nothing


def test_a_failed_sample_has_no_metrics_and_no_warnings(recwarn):
    cfg = load_study(
        {"study": {"n_samples": 8}, "time": {"horizon": 0.1, "substeps": 2}, "gains": {"k1": 1e300}}
    )
    metrics = {c: mc.run_samples(cfg, c, np.arange(8))[0] for c in cfg.study.controllers}
    for c, m in metrics.items():
        assert np.all(m["status"] != STATUS_OK), c
        for name in METRIC_NAMES:
            if name != "status":
                assert np.all(np.isnan(m[name])), (c, name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        summary, paired = study.summarize_metrics(cfg, metrics)
        # even raw inf metrics, as an older file may hold, do not warn
        stats.paired_difference(
            np.full(8, np.inf), np.full(8, np.inf), np.zeros(8, bool), rng=np.random.default_rng(0)
        )
    assert summary["backstepping"]["pos_rms"]["n_ok"] == 0
    assert paired["backstepping_ipd"]["pos_rms"]["n_ok"] == 0


# ----------------------------------------------------------------------------------------
# Fuzzing the parser: load_study returns a valid config or raises StudyError, nothing else

_SPECIAL_FLOATS = st.sampled_from(
    [math.nan, math.inf, -math.inf, 5e-324, -5e-324, 1e308, -1e308, -0.0, 0.0, 1e-9, 1e300]
)
_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    _SPECIAL_FLOATS,
    st.text(max_size=8),
    st.binary(max_size=4),
)
_JUNK = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)


def _plausible(default):
    """Values of the default's type, near it and at the extremes: they pass the type checks
    and reach the value checks."""
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.one_of(
            st.integers(-2, 2 * default + 2),
            st.sampled_from([0, 1, 2**32 - 1, 2**32, 10**9, 10**12, -1]),
        )
    if isinstance(default, float):
        return st.one_of(st.floats(-2 * abs(default) - 1, 2 * abs(default) + 1), _SPECIAL_FLOATS)
    if isinstance(default, str):
        return st.one_of(
            st.just(default),
            st.text(max_size=6),
            st.sampled_from(["a\0b", "n" * 300, ".x", "x/y", "backstepping"]),
        )
    if isinstance(default, list):
        return st.lists(st.sampled_from(["backstepping", "backstepping_ipd", "nope"]), max_size=3)
    return _JUNK


def _section(section: str):
    if section == "uncertainty":
        dists = st.sampled_from(["uniform", "normal", "truncated_normal", "lognormal"])
        numbers = st.lists(
            st.one_of(_SPECIAL_FLOATS, st.floats(-10, 10), st.integers(-3, 3)), max_size=5
        )
        spec = st.one_of(st.dictionaries(dists, numbers, min_size=1, max_size=2), _JUNK)
        keys = st.sampled_from(list(STREAM_ORDER) + ["bogus"])
        return st.dictionaries(keys, spec, max_size=4)
    table = ductjax.model.config._as_dict(StudyConfig()).get(section, {})
    if section == "reference":
        table = table | {"kind": "line", "heading": 0.0, "radius": 1.0, "size": 1.0}
    known = st.fixed_dictionaries({}, optional={k: _plausible(v) for k, v in table.items()})
    junk = st.dictionaries(st.text(max_size=6), _JUNK, max_size=2)
    return st.one_of(known, known, known, junk, _JUNK)


_STUDY_DICTS = st.one_of(
    st.fixed_dictionaries({}, optional={s: _section(s) for s in _SECTIONS}),
    st.dictionaries(st.text(max_size=6), _JUNK, max_size=2),
)


@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(_STUDY_DICTS)
def test_fuzzed_study_dicts_load_or_raise_study_error(raw):
    try:
        cfg = load_study(raw)
    except StudyError as exc:
        assert "\n" not in str(exc)
        return
    assert isinstance(cfg, StudyConfig)
    # a config that loads is one that round-trips and can be estimated
    assert load_study(ductjax.model.config.tomllib.loads(cfg.to_toml())) == cfg
    budget.estimate(cfg)


def test_every_parameter_is_declared_once_with_a_unit_and_a_bound():
    """PARAMETERS holds each field of PlantParams, SensorParams and Gains exactly once, with
    its default, a section, a unit and a bound; the study file's sections list its keys."""
    import dataclasses

    from ductjax.model.params import (
        FINITE,
        NONNEG,
        PARAMETERS,
        POSITIVE,
        Gains,
        PlantParams,
        SensorParams,
        section_keys,
    )

    sections = {PlantParams: {"platform", "brush"}, SensorParams: {"sensor"}, Gains: {"gains"}}
    names = [f.name for cls in sections for f in dataclasses.fields(cls)]
    assert sorted(PARAMETERS) == sorted(names) and len(set(names)) == len(names)
    for cls, allowed in sections.items():
        for f in dataclasses.fields(cls):
            p = PARAMETERS[f.name]
            assert p.name == f.name and p.default == f.default and p.section in allowed, p
            if isinstance(f.default, bool):
                assert p.bound is None and not p.inf_ok, p
            else:
                assert isinstance(f.default, float) and p.unit and p.doc, p
                assert p.bound in (POSITIVE, NONNEG, FINITE), p
    assert [k for k, p in PARAMETERS.items() if p.inf_ok] == ["tau_max"]
    table = ductjax.model.config._as_dict(StudyConfig())
    for s in ("platform", "brush", "sensor", "gains"):
        assert tuple(table[s]) == section_keys(s)
    for k in STREAM_ORDER:  # uncertain: a leaf of the plant, drawn as a float
        assert PARAMETERS[k].section in ("platform", "brush") and not PARAMETERS[k].inf_ok
    assert len(set(STREAM_ORDER)) == len(STREAM_ORDER)


def test_every_parameter_bound_is_checked_from_its_declaration():
    from ductjax.model.params import FINITE, PARAMETERS, POSITIVE

    for k, p in PARAMETERS.items():
        if p.bound is None:
            continue
        where = f"[{p.section}] {k}"
        bad = [-1.0] + ([0.0] if p.bound == POSITIVE else [])
        for v in bad if p.bound != FINITE else []:
            with pytest.raises(StudyError) as e:
                load_study({p.section: {k: v}})
            assert str(e.value) == f"{where}: must be {p.bound}, got {v!r}"
        if p.inf_ok:
            assert getattr(load_study({p.section: {k: math.inf}}).plant, k) == math.inf
        else:
            with pytest.raises(
                StudyError, match=rf"^\[{p.section}\] {k}: must be finite, got inf$"
            ):
                load_study({p.section: {k: math.inf}})


def test_a_field_without_a_declaration_or_declared_twice_is_refused():
    import dataclasses

    from ductjax.model.params import _declared, param

    @dataclasses.dataclass(frozen=True)
    class Declared:
        a: float = param(1.0, "platform", "m", bound="> 0", doc="declared")

    @dataclasses.dataclass(frozen=True)
    class Undeclared:
        b: float = 2.0

    assert list(_declared(Declared)) == ["a"]
    with pytest.raises(TypeError, match="Undeclared.b"):
        _declared(Undeclared)
    with pytest.raises(TypeError, match="Declared.a"):
        _declared(Declared, Declared)
