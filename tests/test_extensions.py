"""The model extensions (docs/model.md §11): load transfer with the CM, motor torque saturation with
``sat_fraction``, sensor noise. Each is off by default; each is checked on a case solvable by
hand, and the closed loop is checked one step at a time against the plant."""

import dataclasses
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax import load_study
from ductjax.engine import montecarlo as mc
from ductjax.model.config import StudyError
from ductjax.model.controllers import CONTROLLERS
from ductjax.model.controllers.backstepping import computed_torque
from ductjax.model.controllers.base import ControlInfo, Controller
from ductjax.model.disturbance import brush_force
from ductjax.model.metrics import METRIC_NAMES
from ductjax.model.params import PlantParams, SensorParams, TimeGrid, cast
from ductjax.model.plant import PlantState, dynamics, integrate, normal_loads, resistance
from ductjax.model.rollout import rollout
from ductjax.model.sensor import noise_sequence

F64 = jnp.float64

# A hand-friendly plant: m g = 80 N, W = 0.2 m, L = 0.3 m, smoothed sign saturated (tanh = 1).
HAND = dict(mass=8.0, gravity=10.0, track=0.2, length=0.3, mu_x=0.1, mu_y=0.5, friction_eps=1e-6)


# ----------------------------------------------------------------------------------------
# Load transfer


def test_load_transfer_without_cm_shift_changes_nothing():
    """dCM = 0: N_R = N_L = m g / 2, so the resistances are those without load transfer."""
    p = cast(PlantParams(), F64)
    half_W = 0.5 * p.track
    np.testing.assert_allclose(
        normal_loads(p, half_W, half_W), [0.5 * 7.823 * 9.81] * 2, rtol=1e-15
    )
    for v, w in [(0.1, 0.0), (0.05, 0.3), (-0.02, -1.0), (0.0, 0.004)]:
        on = resistance(p, v, w, W_R=half_W, W_L=half_W, load_transfer=True)
        off = resistance(p, v, w, W_R=half_W, W_L=half_W)
        np.testing.assert_allclose(on, off, rtol=1e-15, atol=1e-15)


def test_load_transfer_without_cm_shift_gives_the_same_trajectory():
    """No tool mass and no offset: dCM(t) = 0 exactly, and the closed loop is unchanged."""
    cfg = load_study(
        {"study": {"n_samples": 1}, "time": {"horizon": 2.0}, "platform": {"tool_mass": 0.0}}
    )
    on = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, load_transfer=True))
    _, keys = mc.sample_keys(0, np.array([0]))
    for c in sorted(CONTROLLERS):
        m_off, _ = mc.evaluate(cfg, c, {}, disturbance_keys=keys)
        m_on, _ = mc.evaluate(on, c, {}, disturbance_keys=keys)
        for name, a, b in zip(METRIC_NAMES, m_off, m_on):
            np.testing.assert_allclose(b, a, rtol=1e-12, err_msg=name)


def test_shifted_loads_and_resistances_match_hand_values():
    """dCM = +0.02 m (towards the left): W_R = 0.12, W_L = 0.08, so N_R = 80 * 0.08 / 0.2 =
    32 N and N_L = 80 * 0.12 / 0.2 = 48 N."""
    p = cast(PlantParams(**HAND), F64)
    W_R, W_L = 0.12, 0.08
    np.testing.assert_allclose(normal_loads(p, W_R, W_L), (32.0, 48.0), rtol=1e-14)

    # Straight ahead (v = 1, omega = 0): both sides roll forwards, M_lat = 0.
    r = resistance(p, 1.0, 0.0, W_R=W_R, W_L=W_L, load_transfer=True)
    np.testing.assert_allclose((r.R_R, r.R_L, r.R_x), (3.2, 4.8, 8.0), rtol=1e-14)
    # M_r = W_R R_R - W_L R_L = 0.12 * 3.2 - 0.08 * 4.8 = 0: the loads balance the lever arms.
    assert abs(float(r.M_r)) < 1e-15
    # Without load transfer (4 N each side) the same shift gives 0.04 * 4 = 0.16 N m.
    r0 = resistance(p, 1.0, 0.0, W_R=W_R, W_L=W_L)
    np.testing.assert_allclose((r0.R_R, r0.R_L, r0.M_r), (4.0, 4.0, 0.16), rtol=1e-14)

    # Turning on the spot (v = 0, omega = 1): v_R = +0.12, v_L = -0.08.
    r = resistance(p, 0.0, 1.0, W_R=W_R, W_L=W_L, load_transfer=True)
    m_lat = 0.5 * 80.0 * 0.15  # mu_y m g L/2, unchanged by a lateral shift
    np.testing.assert_allclose(
        (r.R_R, r.R_L, r.R_x, r.M_r),
        (3.2, -4.8, -1.6, m_lat + 0.12 * 3.2 + 0.08 * 4.8),
        rtol=1e-14,
    )


def test_the_plant_uses_load_transfer_and_the_controller_does_not():
    p_on = cast(PlantParams(**HAND, inertia=0.5, load_transfer=True), F64)
    p_off = cast(PlantParams(**HAND, inertia=0.5), F64)
    s = PlantState(X=0.0, Y=0.0, phi=0.0, v=1.0, omega=0.0)
    zero = jnp.zeros(2)
    on = dynamics(p_on, s, zero, d=zero, dcm=0.02)
    off = dynamics(p_off, s, zero, d=zero, dcm=0.02)
    np.testing.assert_allclose((on.v, on.omega), (-1.0, 0.0), atol=1e-14)  # -R_x / m, -M_r / I
    np.testing.assert_allclose((off.v, off.omega), (-1.0, -0.16 / 0.5), rtol=1e-14)
    # The controller's nominal model keeps m g / 2 a side, bit for bit.
    u = jnp.array([0.3, -0.7])
    obs = PlantState(X=0.0, Y=0.0, phi=0.0, v=0.08, omega=0.2)
    np.testing.assert_array_equal(computed_torque(p_on, obs, u), computed_torque(p_off, obs, u))


# ----------------------------------------------------------------------------------------
# Saturation


def _trace_run(plant, controller="backstepping_ipd", horizon=2.0, sensor=None, seed_index=0):
    grid = TimeGrid(n_steps=int(round(horizon / 0.01)), dt=0.01, substeps=10, trace_every=1)
    cfg = load_study({})
    _, keys = mc.sample_keys(0, np.array([seed_index]))
    ctrl = controller if isinstance(controller, Controller) else CONTROLLERS[controller]
    m, sig = jax.jit(
        lambda: rollout(
            plant,
            ctrl,
            mc.controller_params(cfg),
            cast(cfg.reference, F64),
            keys[0],
            grid,
            sensor=sensor,
        )
    )()
    return m, sig, keys[0], grid


def test_saturated_run_stays_within_tau_max():
    tau_max = 0.3
    plant = cast(PlantParams(tau_max=tau_max), F64)
    m, sig, _, _ = _trace_run(plant)
    applied = np.maximum(np.abs(np.asarray(sig.tau_R)), np.abs(np.asarray(sig.tau_L)))
    assert applied.max() <= tau_max and float(m.tau_peak) <= tau_max
    assert float(m.tau_peak) == tau_max
    # sat_fraction is the share of samples with a side at the limit (the clip gives it exactly)
    assert 0.0 < float(m.sat_fraction) <= 1.0
    np.testing.assert_allclose(float(m.sat_fraction), np.mean(applied == tau_max), rtol=1e-15)
    free, _, _, _ = _trace_run(cast(PlantParams(), F64))
    assert float(free.sat_fraction) == 0.0
    assert float(free.tau_peak) > tau_max and float(m.pos_rms) > float(free.pos_rms)


def test_sat_fraction_is_zero_exactly_when_unsaturated(short_study):
    cfg = load_study(short_study(n_samples=8))
    for c in cfg.study.controllers:
        ms, _ = mc.run_samples(cfg, c, np.arange(8))
        assert np.all(ms["sat_fraction"] == 0.0)
        assert ms["tau_peak"].max() > 0.5  # torques are not small: the limit is just off
    loose = load_study(short_study(n_samples=8) | {"platform": {"tau_max": 100.0}})
    ms, _ = mc.run_samples(loose, "backstepping", np.arange(8))
    assert np.all(ms["sat_fraction"] == 0.0)


def test_plant_sees_the_applied_torque_the_true_state_and_the_same_brush_forces():
    """Step k to k+1 of a run with every extension on is one plant integration from the
    recorded (true) state, with the recorded (clipped) torque and brush_force(key, k): so the
    plant is fed the saturated torque, and noise leaves the brush forces as they were."""
    plant = cast(PlantParams(tau_max=1.0, load_transfer=True, cm_offset=0.01), F64)
    sensor = cast(
        SensorParams(sigma_xy=0.002, sigma_phi=0.01, sigma_v=0.005, sigma_omega=0.02), F64
    )
    m, sig, key, grid = _trace_run(plant, sensor=sensor)
    assert float(m.sat_fraction) > 0.0
    state = [np.asarray(getattr(sig, f)) for f in PlantState._fields]
    for k in (0, 1, 57, 120, 198):
        s_k = PlantState(*(x[k] for x in state))
        tau = jnp.array([sig.tau_R[k], sig.tau_L[k]])
        nxt = integrate(
            plant,
            s_k,
            tau,
            d=brush_force(plant, key, k),
            t0=sig.t[k],
            dt=grid.dt,
            substeps=grid.substeps,
        )
        np.testing.assert_allclose(nxt, [x[k + 1] for x in state], rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------------------
# Sensor noise


def _spy(inner: Controller) -> Controller:
    """``inner`` that reports its observation: v_c1 = measured X, v_c2 = measured phi. The
    rollout records ev = v_c1 - v and eomega = v_c2 - omega with the true v and omega."""

    def step(cstate, obs, ref, params):
        tau, cstate, _ = inner.step(cstate, obs, ref, params)
        return tau, cstate, ControlInfo(vc1=obs.X, vc2=obs.phi)

    return dataclasses.replace(inner, step=step)


SENSOR = dict(sigma_xy=0.003, sigma_phi=0.02, sigma_v=0.01, sigma_omega=0.05)


def test_controller_sees_the_drawn_noise_and_both_controllers_the_same_draws():
    plant = cast(PlantParams(), F64)
    sensor = cast(SensorParams(**SENSOR), F64)
    seen = {}
    for c in sorted(CONTROLLERS):
        _, sig, key, grid = _trace_run(plant, _spy(CONTROLLERS[c]), sensor=sensor)
        meas_X = np.asarray(sig.ev) + np.asarray(sig.v)
        meas_phi = np.asarray(sig.eomega) + np.asarray(sig.omega)
        seen[c] = (meas_X - np.asarray(sig.X), meas_phi - np.asarray(sig.phi), sig)
    drawn = noise_sequence(sensor, key, grid.n_steps)
    for c, (nX, nphi, _) in seen.items():
        np.testing.assert_allclose(nX, drawn.X, atol=1e-13, err_msg=c)
        np.testing.assert_allclose(nphi, drawn.phi, atol=1e-13, err_msg=c)
    a, b = seen["backstepping"], seen["backstepping_ipd"]
    np.testing.assert_allclose(a[0], b[0], atol=1e-13)
    assert not np.allclose(a[2].X, b[2].X, rtol=0, atol=1e-9)  # different closed loops


def test_noise_has_the_stated_std_and_is_fresh_each_sample():
    sensor = cast(SensorParams(**SENSOR), F64)
    n = 20000
    _, keys = mc.sample_keys(0, np.array([3]))
    seq = noise_sequence(sensor, keys[0], n)
    sigmas = (
        SENSOR["sigma_xy"],
        SENSOR["sigma_xy"],
        SENSOR["sigma_phi"],
        SENSOR["sigma_v"],
        SENSOR["sigma_omega"],
    )
    z = np.stack([np.asarray(x) / s for x, s in zip(seq, sigmas)])  # [5, n], N(0, 1) each
    np.testing.assert_array_less(np.abs(z.mean(axis=1)), 4.0 / np.sqrt(n))  # sd 0.007
    np.testing.assert_allclose(z.std(axis=1), 1.0, atol=0.03)  # sd of the sd: 0.005
    corr = np.corrcoef(z)
    assert np.max(np.abs(corr - np.eye(5))) < 0.03  # components independent
    lag1 = np.mean(z[:, 1:] * z[:, :-1], axis=1)  # and samples independent in time
    np.testing.assert_array_less(np.abs(lag1), 0.03)
    # float32 and float64 studies draw the same noise
    seq32 = noise_sequence(cast(SensorParams(**SENSOR), jnp.float32), keys[0], 100)
    np.testing.assert_allclose(np.stack(seq32), np.stack(seq)[:, :100], rtol=1e-6)


def test_noise_off_is_the_exact_state_and_noise_on_changes_only_the_controller(short_study):
    base = load_study(short_study(n_samples=8))
    zeros = load_study(short_study(n_samples=8) | {"sensor": {k: 0.0 for k in SENSOR}})
    assert mc.sensor_params(zeros) is None
    noisy = load_study(short_study(n_samples=8) | {"sensor": SENSOR})
    for c in base.study.controllers:
        a, ea = mc.run_samples(base, c, np.arange(8))
        b, eb = mc.run_samples(zeros, c, np.arange(8))
        for m in METRIC_NAMES:
            np.testing.assert_array_equal(a[m], b[m], err_msg=m)
        np.testing.assert_array_equal(ea, eb)
        n, _ = mc.run_samples(noisy, c, np.arange(8))
        assert not np.array_equal(n["pos_rms"], a["pos_rms"])
    # the plant and its brush arm are untouched: the CM shift is the same
    ta = mc.run_traces(base, "backstepping", np.arange(2))
    tn = mc.run_traces(noisy, "backstepping", np.arange(2))
    np.testing.assert_array_equal(ta["dcm"], tn["dcm"])


def test_metrics_use_the_true_state():
    plant = cast(PlantParams(), F64)
    sensor = cast(SensorParams(sigma_xy=0.01), F64)  # noise larger than the tracking error
    m, sig, _, _ = _trace_run(plant, sensor=sensor)
    e_true = np.hypot(sig.ex, sig.ey)
    np.testing.assert_allclose(float(m.pos_rms), np.sqrt(np.mean(e_true**2)), rtol=1e-12)
    assert float(m.pos_rms) < 0.01


# ----------------------------------------------------------------------------------------
# Study keys


def test_extension_keys_round_trip():
    cfg = load_study(
        {
            "platform": {"load_transfer": True, "tau_max": 1.38},
            "sensor": {"sigma_xy": 0.001, "sigma_omega": 0.01},
        }
    )
    assert cfg.plant.load_transfer is True and cfg.plant.tau_max == 1.38
    assert load_study(tomllib.loads(cfg.to_toml())) == cfg
    default = load_study({})
    assert default.plant.load_transfer is False and default.plant.tau_max == float("inf")
    assert "tau_max = inf" in default.to_toml()
    assert load_study(tomllib.loads(default.to_toml())) == default
    assert load_study({"platform": {"tau_max": float("inf")}}) == default


@pytest.mark.parametrize(
    "raw, where",
    [
        ({"platform": {"tau_max": 0.0}}, "[platform] tau_max"),
        ({"platform": {"tau_max": -0.3}}, "[platform] tau_max"),
        ({"platform": {"tau_max": float("-inf")}}, "[platform] tau_max"),
        ({"platform": {"tau_max": float("nan")}}, "[platform] tau_max"),
        ({"platform": {"tau_max": "big"}}, "[platform] tau_max"),
        ({"platform": {"load_transfer": 1}}, "[platform] load_transfer"),
        ({"sensor": {"sigma_xy": -0.001}}, "[sensor] sigma_xy"),
        ({"sensor": {"sigma_phi": -1.0}}, "[sensor] sigma_phi"),
        ({"sensor": {"sigma_v": -0.1}}, "[sensor] sigma_v"),
        ({"sensor": {"sigma_omega": float("inf")}}, "[sensor] sigma_omega"),
        ({"sensor": {"sigma_z": 0.1}}, "[sensor] sigma_z"),
        ({"uncertainty": {"tau_max": {"uniform": [1.0, 2.0]}}}, "[uncertainty] tau_max"),
        ({"platform": {"mass": float("inf")}}, "[platform] mass"),  # inf stays a tau_max thing
    ],
)
def test_bad_extension_values_are_rejected_naming_the_key(raw, where):
    with pytest.raises(StudyError) as exc:
        load_study(raw)
    assert str(exc.value).startswith(where), str(exc.value)


def test_extended_paper_study_file_is_valid():
    cfg = load_study(Path(__file__).resolve().parents[1] / "studies/scenario_paper_extended.toml")
    assert cfg.plant.load_transfer and np.isfinite(cfg.plant.tau_max)
    assert cfg.study.n_samples == 200 and cfg.reference_kind == "paper_sine"
