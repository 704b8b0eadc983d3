"""Reference paths: derivatives against finite differences of each path's own position (or,
for the pivot turn, heading) function; C^2 fillets at the duct-route joints; study-file
validation; and a short closed-loop run of every path with both controllers."""

import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.model.config import StudyError, load_study
from ductjax.model.reference import CORNER_CUTBACK, PATHS, DuctRoute, PivotTurn

H = 1e-4  # central-difference step [s]

#: Times [s] to check each path at: dense enough to land in every corner, lobe and phase.
TIMES = {kind: np.linspace(0.37, 59.7, 61) for kind in PATHS}


def _fd(f, t):
    return (f(t + H) - f(t - H)) / (2 * H)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize("kind", sorted(PATHS))
def test_reference_derivatives_match_finite_differences(kind):
    path = PATHS[kind]()
    ts = jnp.asarray(TIMES[kind])
    sample = jax.jit(jax.vmap(path.sample))
    pos = jax.jit(jax.vmap(lambda t: jnp.stack(path.position(t), -1)))

    def field(name):
        return lambda t: np.asarray(getattr(sample(t), name))

    r = sample(ts)
    np.testing.assert_allclose(np.stack([r.X, r.Y], -1), pos(ts), atol=1e-14)
    vel = _fd(lambda t: np.asarray(pos(t)), ts)
    np.testing.assert_allclose(r.v, np.hypot(vel[:, 0], vel[:, 1]), rtol=1e-6, atol=1e-9)
    moving = np.asarray(r.v) > 1e-3  # the heading of the velocity exists only when moving
    assert moving.any()
    np.testing.assert_allclose(
        _wrap(np.asarray(r.phi) - np.arctan2(vel[:, 1], vel[:, 0]))[moving], 0.0, atol=1e-6
    )
    np.testing.assert_allclose(r.omega, _wrap(_fd(field("phi"), ts)), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(r.dv, _fd(field("v"), ts), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(r.domega, _fd(field("omega"), ts), rtol=1e-4, atol=1e-7)


def _derivs(path, t):
    """p, p', p'' [.., 2] at times t, by forward mode (what the reference is built from)."""

    def p(s):
        return jnp.stack(path.position(s))

    def d1(s):
        return jax.jvp(p, (s,), (jnp.ones_like(s),))[1]

    def d2(s):
        return jax.jvp(d1, (s,), (jnp.ones_like(s),))[1]

    return tuple(np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(t))) for f in (p, d1, d2))


@pytest.mark.parametrize("radius", [0.05, 0.2])
def test_duct_route_fillets_are_c2_at_the_joints(radius):
    path = DuctRoute(
        segments=(1.5, 1.0, 1.2, 0.8), turns=("left", "right", "right"), radius=radius, speed=0.1
    )
    joints = path.joint_times()
    assert len(joints) == 6
    v = path.speed
    # Forward-mode derivatives just before and just after each joint agree ...
    eps = 1e-9
    for left, right in zip(_derivs(path, joints - eps), _derivs(path, joints + eps)):
        np.testing.assert_allclose(left, right, atol=1e-7)
    # ... and so do one-sided finite differences of the position itself. The acceleration is
    # zero on the straights, so it must be ~0 on the corner side too: a circular fillet would
    # jump to v^2 / R there, 10^4 times the tolerance.
    h = 1e-4

    position = jax.jit(jax.vmap(lambda s: jnp.stack(path.position(s))))

    def p(t):
        return np.asarray(position(jnp.asarray(t)))

    t = joints
    vel_l, vel_r = (p(t) - p(t - h)) / h, (p(t + h) - p(t)) / h
    acc_l = (p(t) - 2 * p(t - h) + p(t - 2 * h)) / h**2
    acc_r = (p(t + 2 * h) - 2 * p(t + h) + p(t)) / h**2
    np.testing.assert_allclose(vel_l, vel_r, atol=1e-6 * v)
    np.testing.assert_allclose(acc_l, 0.0, atol=1e-4 * v**2 / radius)
    np.testing.assert_allclose(acc_r, 0.0, atol=1e-4 * v**2 / radius)
    # In the middle of each corner the curvature peaks at 1/R (omega_r = v / R).
    mids = 0.5 * (joints[0::2] + joints[1::2])
    r = jax.jit(jax.vmap(path.sample))(jnp.asarray(mids))
    np.testing.assert_allclose(np.abs(r.omega), v / radius, rtol=1e-12)
    np.testing.assert_allclose(r.v, v, rtol=1e-12)


def test_duct_route_follows_its_polyline():
    path = DuctRoute(
        segments=(1.5, 1.0, 1.2, 0.8), turns=("left", "right", "right"), radius=0.1, speed=0.1
    )
    # Vertices (0,0) (1.5,0) (1.5,1) (2.7,1) (2.7,0.2); mid-straight points lie on each edge.
    vertices = np.array([[0, 0], [1.5, 0], [1.5, 1.0], [2.7, 1.0], [2.7, 0.2]])
    headings = [0.0, np.pi / 2, 0.0, -np.pi / 2]
    starts = np.concatenate([[0.0], path.joint_times()[1::2]])  # of the straights [s]
    ends = np.concatenate([path.joint_times()[0::2], [starts[-1] + 10.0]])
    rs = jax.jit(jax.vmap(path.sample))(jnp.asarray(0.5 * (starts + ends)))
    for i in range(len(starts)):
        r = jax.tree_util.tree_map(lambda x, i=i: x[i], rs)
        d = np.array([np.cos(headings[i]), np.sin(headings[i])])
        off = np.array([r.X, r.Y]) - vertices[i]
        assert abs(off[0] * d[1] - off[1] * d[0]) < 1e-12  # on the edge's line
        assert abs(_wrap(float(r.phi) - headings[i])) < 1e-12
    # The straight ends CORNER_CUTBACK R before the first vertex.
    x_end, _ = path.position(jnp.float64(path.joint_times()[0]))
    np.testing.assert_allclose(float(x_end), 1.5 - CORNER_CUTBACK * 0.1, atol=1e-14)


def test_pivot_turn_stops_turns_and_drives_on():
    path = PivotTurn(speed=0.1, approach=2.0, ramp_time=1.0, turn_time=4.0, angle=np.pi / 2)
    r = jax.jit(jax.vmap(path.sample))(jnp.array([0.0, 1.0, 3.0, 5.0, 7.0, 8.0, 20.0]))
    np.testing.assert_allclose(r.v, [0.1, 0.1, 0.0, 0.0, 0.0, 0.1, 0.1], atol=1e-15)
    np.testing.assert_allclose(r.phi, [0, 0, 0, np.pi / 4, np.pi / 2, np.pi / 2, np.pi / 2])
    np.testing.assert_allclose(r.omega[3], (np.pi / 2) * (15 / 8) / 4.0)  # peak of smoothstep'
    # It stops 2 + 0.5 = 2.5 v_r-seconds out and leaves along +Y.
    np.testing.assert_allclose(r.X[4:], 0.25, atol=1e-15)
    np.testing.assert_allclose(r.Y[-1], 0.1 * (20 - 8 + 0.5), rtol=1e-12)


@pytest.mark.parametrize(
    "kind,keys,message",
    [
        ("line", {"speed": 0.0}, "speed: must be > 0"),
        ("circle", {"radius": -1.0}, "radius: must be > 0"),
        ("circle", {"turn": "up"}, "turn: must be"),
        ("figure_eight", {"period": 0.0}, "period: must be > 0"),
        ("duct_route", {"radius": 0.0}, "radius: must be > 0"),
        (
            "duct_route",
            {"segments": [1.0, 1.0], "turns": []},
            "turns: needs one entry per inner vertex \\(1 for 2",
        ),
        (
            "duct_route",
            {"segments": [1.0, 0.3, 1.0], "turns": ["left", "left"]},
            "segments: segment 2 \\(0.3 m\\) is shorter",
        ),
        ("duct_route", {"segments": [1.0, "a"]}, "segments: expected a list of numbers"),
        ("duct_route", {"turns": ["left", "back", "left"]}, "turns: must be"),
        ("pivot_turn", {"angle": 0.0}, "angle: must be != 0"),
        ("pivot_turn", {"approach": -1.0}, "approach: must be >= 0"),
    ],
)
def test_non_physical_path_keys_are_rejected(kind, keys, message):
    with pytest.raises(StudyError, match=f"\\[reference\\] {message}"):
        load_study({"reference": {"kind": kind} | keys})


@pytest.mark.parametrize("kind", sorted(PATHS))
def test_path_keys_round_trip_through_toml(kind):
    extra = {
        "duct_route": {"segments": [2, 1.5], "turns": ["right"]},
        "circle": {"turn": "right"},
    }.get(kind, {})
    cfg = load_study({"reference": {"kind": kind} | extra})
    assert load_study(tomllib.loads(cfg.to_toml())) == cfg
    assert load_study(tomllib.loads(cfg.to_toml())).fingerprint() == cfg.fingerprint()


# A short run that reaches each path's feature: a corner, a lobe tip, the pivot.
SMOKE = {
    "paper_sine": {},
    "line": {"heading": 0.5},
    "circle": {"radius": 0.3},
    "figure_eight": {"size": 0.3, "period": 12.0},
    "duct_route": {"segments": [0.5, 0.4, 0.5], "turns": ["left", "right"], "radius": 0.05},
    "pivot_turn": {"approach": 1.0, "ramp_time": 1.0, "turn_time": 3.0},
}


# slow: the default run must stay under 10 min with a cold compilation cache (README): three of
# the single shapes run with -m slow, the other paths in the default run; each path and
# controller is a program of its own, so the default run drives the paper's path with both
# controllers and the others with the I-PD one (both with -m slow)
SLOW_PATHS = {"circle", "figure_eight", "pivot_turn"}
BOTH_CONTROLLERS = {"paper_sine"}


def _path_params():
    for k in sorted(PATHS):
        if k in SLOW_PATHS:
            yield pytest.param(k, None, marks=pytest.mark.slow, id=k)
        elif k in BOTH_CONTROLLERS:
            yield pytest.param(k, None, id=k)
        else:
            for c in ("backstepping_ipd", "backstepping"):
                marks = pytest.mark.slow if c == "backstepping" else ()
                yield pytest.param(k, (c,), marks=marks, id=f"{k}-{c}")


@pytest.mark.parametrize(("kind", "controllers"), _path_params())
def test_every_path_runs_closed_loop_with_both_controllers(kind, controllers):
    from ductjax.engine.montecarlo import run_nominal

    cfg = load_study(
        {
            "reference": {"kind": kind} | SMOKE[kind],
            "time": {"horizon": 8.0, "substeps": 2},
            "study": {"trace_every": 100},
        }
    )
    for controller in controllers or cfg.study.controllers:
        metrics, _ = run_nominal(cfg, controller)
        assert int(metrics["status"]) == 0, (kind, controller, metrics)
        assert float(metrics["pos_max"]) < 0.05, (kind, controller, metrics)
