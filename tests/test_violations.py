"""Where a requirement formula is violated (ductjax/engine/violations.py, docs/model.md §16, "Where
a formula is violated"): the witness set on hand-made signals whose violated samples are
known, against rtamt's robustness of the operands on random ones, non-empty exactly where
ρ < 0; the worst sample of each formula stored by ``run`` (docs/results-format.md,
``/requirements/<c>/<name>/worst``), kept by ``verify``, and the report's figures of it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ductjax.engine.violations import intervals, violated
from ductjax.model import stl

DT = 0.01
N = 240
KINDS = {"x": "real", "y": "real", "p": "bool", "q": "bool"}


def _mask(n: int, *runs: tuple[int, int]) -> np.ndarray:
    out = np.zeros(n, bool)
    for a, b in runs:
        out[a:b] = True
    return out


def _violated(formula: str, signals) -> tuple[np.ndarray, float]:
    m = stl.compile(formula, DT, N, signals_known=KINDS)
    return violated(m, signals), float(m.rho(signals))


# ---------------------------------------------------------------------------------------------
# Hand-made signals


def test_always_is_violated_where_its_predicate_fails():
    x = np.zeros(N)
    x[20:25], x[200] = 2.0, 3.0
    v, rho = _violated("always[0, T] (x <= 1)", {"x": x})
    np.testing.assert_array_equal(v, x > 1)
    assert rho == -2.0
    # a window [0.5 s, 1 s]: only the samples inside it
    v, _ = _violated("always[0.1, 1] (x <= 1)", {"x": x})
    np.testing.assert_array_equal(v, _mask(N, (20, 25)))
    # each violated step stands for its control period
    np.testing.assert_allclose(
        intervals(x > 1, np.arange(N) * DT, DT), [[0.2, 0.25], [2.0, 2.01]], atol=1e-12
    )


def test_no_long_saturation_is_violated_where_a_long_run_starts():
    """not eventually[0, T] always[0, 0.05] q: the samples from which q holds for the next
    0.05 s (6 samples): a run of 10 true samples from 30 gives 30..34, one of 4 nothing."""
    q = _mask(N, (30, 40), (100, 104))
    v, rho = _violated("not eventually[0, T] always[0, 0.05] q", {"q": q})
    np.testing.assert_array_equal(v, _mask(N, (30, 35)))
    assert rho == -math.inf


def test_eventually_follows_its_best_instant():
    """eventually[0, 0.1] always[0, T] (abs(x) <= 1): the best start in [0, 10] is the
    first one after which |x| exceeds 1 the least; from there, where |x| > 1."""
    x = np.zeros(N)
    x[3] = 5.0  # a start before 4 sees it
    x[150:160] = -1.5  # every start sees this: rho = -0.5
    v, rho = _violated("eventually[0, 0.1] always[0, T] (abs(x) <= 1)", {"x": x})
    assert rho == -0.5
    np.testing.assert_array_equal(v, _mask(N, (150, 160)))


def test_settle_after_a_flag_shows_the_window_that_failed():
    """always[0, T] (p -> eventually[0, 0.3] always[0, 0.1] (y <= 0.5)): after the flag at
    50, y stays above 0.5 until 100; the best start of [50, 80] is 80 (y <= 0.5 from 100 on
    comes closest), whose window [80, 90] is violated; the flag at 150 settles."""
    y = np.zeros(N)
    y[50:100] = np.linspace(2.0, 1.0, 50)  # falling: the latest start is the best
    p = np.zeros(N, bool)
    p[[50, 150]] = True
    v, rho = _violated(
        "always[0, T] (p -> eventually[0, 0.3] always[0, 0.1] (y <= 0.5))", {"y": y, "p": p}
    )
    assert rho < 0
    np.testing.assert_array_equal(v, _mask(N, (80, 91)))


def test_a_formula_that_holds_is_violated_nowhere():
    x = np.zeros(N)
    v, rho = _violated("always[0, T] (x <= 1) and eventually[0, T] (x >= 0)", {"x": x})
    assert rho >= 0 and not v.any()


# ---------------------------------------------------------------------------------------------
# Against rtamt, on random signals

rtamt = pytest.importorskip("rtamt")


def _signals(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {s: np.cumsum(rng.normal(0.0, 0.3, N)) + rng.normal(0, 1) for s in ("x", "y")}
    for s in ("p", "q"):
        out[s] = np.repeat(rng.random(N // 4 + 1) < 0.5, 4)[:N]
    return out


def _rtamt(formula: str, signals) -> np.ndarray:
    """rtamt's robustness of ``formula`` (its syntax) at every sample (booleans +-inf)."""
    spec = rtamt.StlDiscreteTimeSpecification()
    for s in KINDS:
        spec.declare_var(s, "float")
    spec.set_sampling_period(10, "ms", 0.1)
    spec.spec = formula
    spec.parse()
    data = {"time": [k * DT for k in range(N)]}
    for s, kind in KINDS.items():
        v = signals[s]
        data[s] = (
            [math.inf if b else -math.inf for b in v] if kind == "bool" else list(map(float, v))
        )
    return np.array([r for _, r in spec.evaluate(data)])


@pytest.mark.parametrize("seed", range(4))
def test_always_of_a_nested_formula_agrees_with_rtamt(seed):
    """always[0, T] (p -> eventually[0, 0.3] always[0, 0.1] (y <= 0.5)), checked from
    rtamt's robustness of its operands: the failing flags F (rtamt's ρ of the implication <
    0), each one's best start u* (the first largest rtamt ρ of the inner always over its
    window) and from there the samples of [u*, u* + 10] where y > 0.5."""
    sig = _signals(seed)
    sig["y"] = sig["y"] - np.median(sig["y"]) + 0.5  # y crosses 0.5: some flags fail
    ours, rho = _violated("always[0, T] (p -> eventually[0, 0.3] always[0, 0.1] (y <= 0.5))", sig)
    implication = _rtamt("(p -> eventually[0ms:300ms](always[0ms:100ms]((y <= 0.5))))", sig)
    inner = _rtamt("always[0ms:100ms]((y <= 0.5))", sig)
    want = np.zeros(N, bool)
    for k in np.flatnonzero(implication < 0):
        hi = min(k + 30, N - 1)
        u = k + int(np.argmax(inner[k : hi + 1]))
        for j in range(u, min(u + 10, N - 1) + 1):
            want[j] |= sig["y"][j] > 0.5
    assert rho < 0 and want.any()
    np.testing.assert_array_equal(ours, want)


FORMULAS = (
    "always[0, T] (x <= 1.5)",
    "eventually[2.3, T] (x >= 0)",
    "always[0, T - 0.3] eventually[0, 0.3] (x >= 0)",
    "not eventually[0, T] always[0, 0.05] q",
    "(x >= -1) until[0.05, 0.25] p",
    "always[0, T] ((x <= 2) until[0.01, 0.15] ((y >= -1) until[0, 0.1] not q))",
    "eventually[1, T] (p and (x > 0)) or always[0.5, 2] (abs(y) < 3)",
    "not (always[0, 1] (x <= 0) -> eventually[0, 0.2] (y >= 0 and not p))",
    "always[0, T] (q -> eventually[0, 0.3] always[0, 0.1] (abs(y) <= 0.5))",
)


@pytest.mark.parametrize("formula", FORMULAS)
def test_violated_somewhere_exactly_where_rho_is_negative(formula):
    for seed in range(6):
        v, rho = _violated(formula, _signals(seed))
        assert v.any() == (rho < 0), (formula, seed, rho)


# ---------------------------------------------------------------------------------------------
# The study: run stores the worst samples, verify keeps them, the report draws them

TRACK_C = 0.002


def _study(tmp_path, **requirements):
    return {
        "study": {
            "name": "viol",
            "n_samples": 8,
            "chunk_size": 8,
            "trace_samples": 0,
            "trace_every": 1,  # /errors then holds e_pos at every control step
            "controllers": ["backstepping"],
            "out": str(tmp_path / "viol.h5"),
        },
        "time": {"horizon": 2.0},
        "platform": {"tau_max": 1.0},
        "requirements": requirements,
    }


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    from ductjax import store
    from ductjax.analysis.study import run_study
    from ductjax.model.config import load_study

    tmp = tmp_path_factory.mktemp("viol")
    d = _study(
        tmp,
        pos_max=0.05,
        track={"formula": f"always[0, T] (e_pos <= {TRACK_C})"},
        sat={"formula": "not eventually[0, T] always[0, 0.1] saturated"},
        settle={"formula": "eventually[0, 0.5] always[0, 0.3] (abs(ephi) <= 0.001)"},
    )
    cfg = load_study(d)
    return cfg, store.open_results(run_study(cfg, progress=False))


def test_run_stores_each_formulas_worst_sample(finished):
    cfg, res = finished
    req = res.requirements["backstepping"]
    errors = np.asarray(res.errors["backstepping"], np.float64)  # float32 e_pos [n, N]
    for name, _ in cfg.requirements.formulas:
        w = req[name]["worst"]
        k = int(w["attrs"]["sample"])
        assert k == int(req[name]["worst_samples"][0])
        # the re-simulation's rho is the study's, to rounding
        a, b = float(w["attrs"]["rho"]), float(req[name]["rho"][k])
        assert a == b or abs(a - b) <= 1e-12 * max(1.0, abs(b)), (name, a, b)
        np.testing.assert_allclose(w["t"], np.arange(cfg.time.n_steps) * cfg.time.control_dt)
        assert w["violated"].dtype == bool and w["violated"].any() == (req[name]["rho"][k] < 0)
    assert "worst" not in req["pos_max"]  # a limit has no formula to follow
    track = req["track"]["worst"]
    k = int(track["attrs"]["sample"])
    # its e_pos is the study's (float32 in /errors), and it is violated where e_pos > c
    np.testing.assert_allclose(track["e_pos"], errors[k], rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(track["violated"], track["e_pos"] > TRACK_C)
    assert req["sat"]["worst"]["saturated"].dtype == bool


def test_the_worst_samples_datasets_are_documented(finished):
    from test_results_format_doc import DOC, undocumented

    _, res = finished
    assert undocumented(res.path, DOC.read_text(encoding="utf-8")) == []


def test_verify_keeps_the_worst_samples(finished):
    from ductjax.commands.verify import verify

    cfg, res = finished
    _, tree, rewritten = verify(cfg, res.path, "viol.toml")
    assert not rewritten  # byte for byte: the worst samples kept as run wrote them
    np.testing.assert_array_equal(
        tree["backstepping"]["track"]["worst"]["violated"],
        res.requirements["backstepping"]["track"]["worst"]["violated"],
    )


def test_the_report_draws_the_rho_and_worst_sample_figures(finished, tmp_path):
    from ductjax.figures import views
    from ductjax.figures.report import render_html

    _, res = finished
    paths = views.group_figures("requirements", res.requirements, tmp_path, results=res)
    names = [p.stem for p in paths]
    assert names == ["requirements_p_fail", "requirements_rho", "requirements_worst"]
    assert all(p.stat().st_size > 1000 for p in paths)
    specs = views.view("requirements").figures(res.requirements, res)
    page = render_html(res, list(zip(specs, paths)), "png")
    assert 'id="requirements_rho"' in page and 'id="requirements_worst"' in page


def test_a_study_without_formulas_draws_neither(committed):
    """paper_mc's requirements are limits only: its p_fail figure alone, and no failure."""
    from ductjax import store
    from ductjax.figures.report import report_figures

    res = store.open_results(committed("results/paper_mc/paper_mc.h5"))
    names = [f.name for f in report_figures(res)]
    assert "requirements_p_fail" in names
    assert "requirements_rho" not in names and "requirements_worst" not in names


def test_a_file_without_worst_samples_draws_the_rho_figure_alone(finished, tmp_path):
    """A results file written before the worst samples were stored (its /requirements
    without ``worst``): the ρ figure, and no worst-sample figure."""
    import copy

    from ductjax.figures.views import runs

    _, res = finished
    req = copy.deepcopy(res.requirements)
    for c in req["attrs"]["controllers"]:
        for v in req[c].values():
            v.pop("worst", None)
    figs = runs._requirements_figures(req, res)
    assert [f.name for f in figs] == ["requirements_p_fail", "requirements_rho"]
    figs[1].draw()
