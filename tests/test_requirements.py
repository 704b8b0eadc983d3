"""Requirements as formulas wired through the study (docs/model.md, "Requirements as
formulas"): the signal registry, the ``[requirements.<name>] formula`` tables checked before
anything runs, rho computed inside the compiled study and stored per sample in
``/requirements``, equal to :class:`ductjax.model.stl.Monitor` on the recorded full-rate signals,
the scalar limits' sugar bit for bit, and the verdicts read from rho."""

from __future__ import annotations

import dataclasses
import html
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.engine import verdicts
from ductjax.model import signals, stl
from ductjax.model.config import StudyError, load_study
from ductjax.model.metrics import STATUS_DIVERGED, STATUS_OK, safe_sqrt
from ductjax.model.reference import DuctRoute
from ductjax.model.signals import RHO_PREFIX

FORMULAS = {
    "track": "always[0, T] (e_pos <= 0.05)",  # the pos_max sugar, as a formula
    "settle": "eventually[0, 0.5] always[0, 0.3] (abs(ephi) <= 0.01)",
    "lateral": "not (abs(ey) >= 0.02 until[0.1, 1] e_pos <= 0.001)",
}


def _study(tmp_path=None, **requirements):
    d = {
        "study": {
            "name": "req",
            "n_samples": 8,
            "chunk_size": 8,
            "trace_samples": 3,
            "trace_every": 1,  # the traces are then the full-rate signals
            "controllers": ["backstepping"],
        },
        "time": {"horizon": 2.0},
        "requirements": {"pos_max": 0.05}
        | {k: {"formula": v} for k, v in FORMULAS.items()}
        | requirements,
    }
    if tmp_path is not None:
        d["study"]["out"] = str(tmp_path / "req.h5")
    return d


# ---------------------------------------------------------------------------------------------
# The registry


def test_available_signals_follow_the_study():
    base = signals.available(load_study({}).reference, float("inf"))
    assert {"e_pos", "ex", "ey", "ephi", "ev", "eomega", "tau_R", "tau_L", "v", "t"} <= set(base)
    assert not {"saturated", "in_corner", "wall_clearance"} & set(base)
    assert signals.available(DuctRoute(), 2.0)["saturated"] == "bool"
    duct = signals.available(DuctRoute(), float("inf"))
    assert duct["in_corner"] == duct["corner_exit"] == "bool" and "wall_left" not in duct
    walls = signals.available(DuctRoute(duct_width=0.33), float("inf"))
    assert {walls[k] for k in ("wall_left", "wall_right", "wall_clearance")} == {"real"}
    assert all(signals.SIGNALS[k].unit is not None for k in walls)


def test_lateral_offset_is_the_distance_to_the_centre_line():
    """Points put at a known offset d along the centre line's normal, a few cm ahead of or
    behind the reference (a lagging robot), in straights and corners: Newton's projection
    gives d back."""
    route = DuctRoute(duct_width=0.33)
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 60, 200)
    lag = rng.uniform(-0.5, 0.5, 200)  # [s] at 0.1 m/s: +-5 cm along the path
    d = rng.uniform(-0.165, 0.165, 200)

    def point(t, lag, d):
        (x, y), (vx, vy) = jax.jvp(route.position, (t + lag,), (1.0,))
        speed = jnp.hypot(vx, vy)
        return x - d * vy / speed, y + d * vx / speed

    x, y = jax.vmap(point)(t, lag, d)
    got = jax.vmap(route.lateral_offset)(x, y, jnp.asarray(t))
    np.testing.assert_allclose(np.asarray(got), d, rtol=0, atol=1e-12)


def test_lateral_offset_of_far_points_is_the_distance_to_the_nearest_point():
    """Points anywhere within 0.3 m of the reference point (the robot off by that much, on
    either side of a corner): |d| is the distance to a dense polyline of the centre line."""
    route = DuctRoute(duct_width=0.33)
    dense = np.linspace(-10.0, 70.0, 160001)  # 0.05 mm of path apart
    cx, cy = (np.asarray(v) for v in jax.jit(jax.vmap(route.position))(jnp.asarray(dense)))
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 60, 300)
    x0, y0 = (np.asarray(v) for v in jax.vmap(route.position)(jnp.asarray(t)))
    ang, rad = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0, 0.3, 300)
    x, y = x0 + rad * np.cos(ang), y0 + rad * np.sin(ang)
    got = np.abs(np.asarray(jax.jit(jax.vmap(route.lateral_offset))(x, y, t)))
    want = np.array([np.min(np.hypot(cx - a, cy - b)) for a, b in zip(x, y)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_corner_flags_follow_the_route():
    route = DuctRoute()
    joints = route.joint_times()  # corner 1 is [joints[0], joints[1]]
    inside = jax.vmap(route.in_corner)(jnp.asarray([0.0, joints[0] + 0.1, joints[1] + 0.1]))
    assert np.asarray(inside).tolist() == [False, True, False]


@pytest.mark.parametrize(
    "reference, message",
    [
        ({"duct_width": -0.1}, "duct_width: must be a finite number >= 0"),
        ({"duct_width": 0.5}, "duct_width: 0.5 m is wider than twice the corners' radius"),
    ],
)
def test_duct_width_is_validated(reference, message):
    with pytest.raises(StudyError, match=message):
        load_study({"reference": {"kind": "duct_route"} | reference})


def test_duct_width_unset_leaves_the_resolved_config_as_it_was():
    cfg = load_study({"reference": {"kind": "duct_route"}})
    assert "duct_width" not in cfg.to_toml()
    set_ = load_study({"reference": {"kind": "duct_route", "duct_width": 0.33}})
    assert "duct_width = 0.33" in set_.to_toml()


# ---------------------------------------------------------------------------------------------
# The study file


@pytest.mark.parametrize(
    "formula, message",
    [
        (
            "always[0, T] (e_psos <= 0.01)",
            r"\[requirements.bad\] formula, column 15: unknown signal 'e_psos'; the known "
            r"signals are: e_pos, eomega, ephi, ev, ex, ey, omega, saturated, t, tau_L, tau_R, v",
        ),
        (
            "always[0, 3] (e_pos <= 0.01)",
            r"\[requirements.bad\] formula, column 11: expected an upper bound within the "
            r"horizon T = 2 s, found 3 s",
        ),
        (
            "always[0, T] (saturated >= 1)",
            r"\[requirements.bad\] formula, column 15: 'saturated' is a boolean signal",
        ),
    ],
)
def test_bad_formulas_are_refused_before_anything_runs(formula, message):
    d = _study()
    d["platform"] = {"tau_max": 2.0}  # so that saturated exists
    d["requirements"]["bad"] = {"formula": formula}
    with pytest.raises(StudyError, match=message):
        load_study(d)


def test_a_bad_formula_exits_2_with_one_line(tmp_path):
    study = tmp_path / "bad.toml"
    study.write_text(
        '[study]\nname = "bad"\n[time]\nhorizon = 2.0\n'
        '[requirements.stay]\nformula = "always[0, T] (wall <= 1)"\n'
    )
    r = subprocess.run(
        [sys.executable, "-m", "ductjax", "run", str(study), "-q"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ductjax: error: ")
    assert "[requirements.stay] formula, column 15: unknown signal 'wall'" in lines[0]
    assert not list(tmp_path.glob("results*"))


@pytest.mark.parametrize(
    "table, message",
    [
        ({"all": {"formula": "always[0, T] (e_pos <= 1)"}}, "name must be a word"),
        ({"x": {"formula": "always[0, T] (e_pos <= 1)", "y": 1}}, "expected exactly one key"),
        ({"x": {"formula": 3}}, r"\[requirements.x\] formula: expected a string"),
    ],
)
def test_requirement_tables_are_checked(table, message):
    with pytest.raises(StudyError, match=message):
        load_study({"requirements": table})


def test_stop_when_takes_a_formula_requirement():
    d = _study()
    d["study"]["stop_when"] = {"requirement": "settle", "p_fail_upper": 0.5}
    assert load_study(d).study.stop_when.name == "settle"


# ---------------------------------------------------------------------------------------------
# The verdicts read rho


def test_verdicts_fail_where_rho_is_negative_or_the_status_is_not_ok():
    rho = np.array([0.1, 0.0, -0.2, np.inf, -np.inf, np.nan, 0.3])
    status = np.full(7, STATUS_OK, np.int8)
    status[6] = STATUS_DIVERGED
    metrics = {"status": status, "pos_max": np.full(7, 0.01), RHO_PREFIX + "f": rho}
    formulas = (("f", "always[0, T] (e_pos <= 1)"),)
    fail = verdicts.fail_masks(metrics, (("pos_max", 0.05),), formulas)
    assert fail["f"].tolist() == [False, False, True, False, True, True, True]
    assert fail[verdicts.ALL].tolist() == fail["f"].tolist()
    tree = verdicts.requirements_tree(
        {"a": metrics, "b": metrics},
        ["a", "b"],
        (("pos_max", 0.05),),
        confidence=0.95,
        eps=0.01,
        formulas=formulas,
    )
    v = tree["a"]["f"]
    assert v["attrs"]["n_fail"] == 4 and v["attrs"]["formula"] == formulas[0][1]
    assert np.isnan(v["attrs"]["limit"])
    np.testing.assert_array_equal(v["rho"], rho)
    lo, hi = verdicts.clopper_pearson(4, 7, 0.95)
    assert (v["attrs"]["p_fail_lo"], v["attrs"]["p_fail_hi"]) == (lo, hi)
    assert tree["attrs"]["requirements"] == ["pos_max", "f", "all"]
    assert "  f " in verdicts.format_verdicts(tree)


# ---------------------------------------------------------------------------------------------
# rho inside the compiled study


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    from ductjax import store
    from ductjax.analysis.study import run_study

    tmp = tmp_path_factory.mktemp("req")
    cfg = load_study(_study(tmp))
    path = run_study(cfg, progress=False)
    return cfg, store.open_results(path)


def _full_rate(traces: dict, i: int) -> dict[str, np.ndarray]:
    """The registry's signals of trace sample i from its recorded full-rate signals."""
    ex, ey = traces["ex"][i], traces["ey"][i]
    return {
        "e_pos": np.asarray(safe_sqrt(jnp.asarray(ex * ex + ey * ey))),
        "ephi": traces["ephi"][i],
        "ey": ey,
    }


def test_compiled_rho_equals_the_monitor_on_the_recorded_signals(finished):
    cfg, res = finished
    monitors = {m.name: m for m in cfg.monitors()}
    req = res.requirements["backstepping"]
    traces = res.traces["backstepping"]
    assert traces["ex"].shape == (3, cfg.time.n_steps)
    for i in range(3):
        sig = _full_rate(traces, i)
        for name in FORMULAS:
            want = float(monitors[name].rho(sig))
            assert abs(req[name]["rho"][i] - want) <= 1e-12 * max(1.0, abs(want)), name


def test_the_sugar_is_bitwise_the_limit_minus_the_metric(finished):
    """always[0, T] (e_pos <= c) has rho = c - pos_max, bit for bit, and the same verdict."""
    _, res = finished
    req = res.requirements["backstepping"]
    pos_max = res.metrics["backstepping"]["pos_max"]
    np.testing.assert_array_equal(req["track"]["rho"], 0.05 - pos_max)
    assert req["track"]["attrs"]["n_fail"] == req["pos_max"]["attrs"]["n_fail"]
    np.testing.assert_array_equal(req["track"]["worst_margins"], req["pos_max"]["worst_margins"])


def test_verify_rederives_the_verdicts_from_the_stored_rho(finished, tmp_path):
    from ductjax.commands.verify import verify

    cfg, res = finished
    _, tree, rewritten = verify(cfg, res.path, "req.toml")
    assert not rewritten  # the same verdicts: the file is left byte for byte
    np.testing.assert_array_equal(
        tree["backstepping"]["settle"]["rho"], res.requirements["backstepping"]["settle"]["rho"]
    )
    # another formula: its rho is not in the file (computed while simulating), so refused
    other = load_study(_study(settle={"formula": "always[0, T] (e_pos <= 0.5)"}))
    changed = dataclasses.replace(cfg, requirements=other.requirements)
    with pytest.raises(StudyError):
        verify(changed, res.path, "req.toml")


def test_stl_monitor_is_the_one_the_config_compiles():
    cfg = load_study(_study())
    m = dict((m.name, m) for m in cfg.monitors())
    assert isinstance(m["settle"], stl.Monitor) and m["settle"].n_steps == 200


def test_budget_counts_the_requirement_signals_linearly_in_the_horizon():
    from ductjax.engine import budget

    plain = budget.estimate(load_study({"time": {"horizon": 6.0}})).memory
    assert "requirement signals" not in plain

    def signals_bytes(horizon):
        d = _study()
        d["time"]["horizon"] = horizon
        return budget.estimate(load_study(d)).memory["requirement signals"]

    # e_pos, ephi, ey; the deepest formula has 2 windowed operators (until counts 2)
    per_sample = (3 + budget.MONITOR_ARRAYS * 2) * 8
    assert signals_bytes(6.0) == 8 * per_sample * 600
    assert signals_bytes(60.0) == 10 * signals_bytes(6.0)


def test_rare_limit_state_of_a_formula_is_minus_rho():
    """g = -rho: for always[0, T] (e_pos <= 0.05), g = pos_max - 0.05 of the same runs."""
    from ductjax.analysis import rare
    from ductjax.engine import montecarlo as mc

    d = _study()
    d["time"]["horizon"] = 1.0
    d["requirements"] = {"track": {"formula": FORMULAS["track"]}}
    d["rare"] = {"n_per_level": 80, "p0": 0.1}
    cfg = load_study(d)
    z = np.random.default_rng(1).normal(size=(8, len(cfg.uncertainty)))
    keys = np.arange(8)
    g = rare.study_limit_state(cfg, "backstepping")(z, keys)
    _, dist = mc.sample_keys(cfg.study.seed, (rare.KEY_BASE + keys).astype(np.uint32))
    m, _, rho = mc.evaluate(
        cfg,
        "backstepping",
        rare.to_physical(cfg, z),
        disturbance_keys=dist,
        pad_to=8,
        observe=rare._nothing,
        monitors=cfg.monitors(),
    )
    np.testing.assert_array_equal(rho[:, 0], 0.05 - m.pos_max)
    np.testing.assert_array_equal(g, -rho[:, 0])


def test_stop_when_reads_the_formulas_rho():
    """stop_when p_fail_upper on a formula counts the samples with rho < 0."""
    from ductjax.analysis.study import stop_check

    d = _study()
    d["study"]["stop_when"] = {"requirement": "settle", "p_fail_upper": 0.5}
    cfg = load_study(d)
    n = 40
    rho = np.where(np.arange(n) < 2, -1.0, 1.0)  # 2 failures in 40
    ms = {"status": np.zeros(n, np.int8), RHO_PREFIX + "settle": rho}
    ms |= {k: np.zeros(n) for k in ("pos_max",)} | {RHO_PREFIX + k: rho for k in FORMULAS}
    holds, line = stop_check(cfg, {"backstepping": ms})
    ub = verdicts.upper_bound(2, n, cfg.requirements.confidence)
    assert holds == (ub < 0.5) and holds
    assert f"p_fail 2/{n}, upper bound {ub:.4g}" in line


def test_the_report_sweeps_the_limits_only(finished):
    """The p_fail-against-limit figure sweeps a metric's limit; a formula has none, and the
    report of a study with formulas draws it for its limits without failing."""
    from ductjax.figures.views import runs

    _, res = finished
    ctrls, limits = runs.stored_limits(res.requirements)
    assert ctrls == ["backstepping"] and limits == (("pos_max", 0.05),)
    figs = runs._requirements_figures(res.requirements, res)
    # then the rho of every requirement and the formulas' worst samples (tests/test_violations.py)
    assert [f.name for f in figs] == [
        "requirements_p_fail",
        "requirements_rho",
        "requirements_worst",
    ]


def test_the_report_gives_the_verdict_of_every_formula(finished):
    """The report's verdict lines and its verdict table name each formula requirement, with
    its p_fail as the file holds it (a study of formulas only used to show no verdict)."""
    from ductjax.figures.report import render_html
    from ductjax.figures.views.runs import stored_requirements

    cfg, res = finished
    ctrls, labels = stored_requirements(res.requirements)
    assert [r for r, _ in labels] == [r for r, _ in cfg.requirements.limits] + [
        r for r, _ in cfg.requirements.formulas
    ]
    page = render_html(res, [], "png")
    top = page[: page.index("Requirement verdicts")]
    for name, formula in cfg.requirements.formulas:
        assert name in top  # the verdict at the top names it
        assert html.escape(formula) in page  # the table gives it whole
        n_fail = int(res.requirements["backstepping"][name]["attrs"]["n_fail"])
        assert f"({n_fail} of {len(res.metrics['backstepping']['status'])})" in page
