"""Tier 1-3 checks of the model: analytic cases, RK4 order, an independent integrator."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.model.controllers import CONTROLLERS
from ductjax.model.controllers.backstepping_ipd import ipd_init, ipd_update
from ductjax.model.disturbance import disturbance_sequence
from ductjax.model.params import ControllerParams, Gains, PlantParams, TimeGrid, cast
from ductjax.model.plant import PlantState, cm_shift, integrate
from ductjax.model.reference import PaperSine
from ductjax.model.rollout import rollout
from ductjax.model.tracking import wrap_angle

F64 = jnp.float64


def _cparams(plant, gains=None, dt=0.01):
    gains = Gains() if gains is None else gains
    return ControllerParams(gains=cast(gains, F64), model=cast(plant, F64), dt=jnp.float64(dt))


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_straight_line_balances_rolling_resistance(controller):
    """No disturbance, no CM shift, a straight line at constant speed: e stays 0 and
    tau_R = tau_L = (r/2) R_x with R_x = mu_x m g tanh(v/eps) at every sample."""
    plant = PlantParams(tool_mass=0.0, disturbance_fraction=0.0)
    path = PaperSine(speed=0.1, amplitude=0.0)
    grid = TimeGrid(n_steps=500, dt=0.01, substeps=10, trace_every=1)
    m, sig = jax.jit(
        lambda: rollout(
            cast(plant, F64),
            CONTROLLERS[controller],
            _cparams(plant),
            cast(path, F64),
            jax.random.key(0),
            grid,
        )
    )()
    R_x = 0.1 * 7.823 * 9.81 * math.tanh(0.1 / 0.01)
    expected = 0.5 * 0.05 * R_x
    np.testing.assert_allclose(sig.tau_R, expected, rtol=1e-12)
    np.testing.assert_allclose(sig.tau_L, expected, rtol=1e-12)
    assert float(jnp.max(jnp.abs(sig.ex))) < 1e-12
    assert float(jnp.max(jnp.abs(sig.ey))) < 1e-12
    assert float(m.pos_max) < 1e-12
    np.testing.assert_allclose(sig.X, 0.1 * sig.t, atol=1e-12)


def _open_loop(substeps, T=1.0):
    """Integrate the plant over [0, T] with fixed torque and disturbance, CM shift on.

    A wide friction_eps keeps the smoothed sign non-stiff, so that the steps tried are in
    RK4's asymptotic range (with eps = 0.01 m/s, a zero crossing of a slip speed needs
    h << 2 ms)."""
    p = cast(PlantParams(arm_frequency=0.5, friction_eps=0.5), F64)
    s = PlantState(*(jnp.float64(x) for x in (0.0, 0.0, 0.3, 0.2, 0.4)))
    tau = jnp.array([0.9, 0.4])
    d = jnp.array([1.5, -2.0])
    return jax.jit(integrate, static_argnames=("substeps",))(
        p, s, tau, d=d, t0=0.0, dt=T, substeps=substeps
    )


def test_rk4_fourth_order():
    """Halving h divides the error against a fine solution by about 2^4 = 16."""
    fine = np.array(_open_loop(4096))
    errs = [np.max(np.abs(np.array(_open_loop(n)) - fine)) for n in (32, 64, 128)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    for r in ratios:
        assert 14.0 < r < 18.5, (errs, ratios)


def test_wrap_angle_range_and_gradient():
    a = jnp.array([-3 * np.pi, -np.pi, -0.1, np.pi, np.pi + 0.1, 7.0])
    w = wrap_angle(a)
    assert bool(jnp.all((w > -np.pi) & (w <= np.pi)))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.grad(wrap_angle))(a), 1.0)


def test_ipd_hand_sequence():
    """Eq. 15 with kp=2, Ti=0.5, Td=1, eta=0.1, dt=0.1 (beta = 5, eta beta - 1 = -0.5), worked
    by hand for e_x = 1, 2, 2, 0 and e_y = -1, -1, -1, -1."""
    g = Gains(kp=2.0, Ti=0.5, Td=1.0, eta=0.1)
    cp = ControllerParams(gains=g, model=PlantParams(), dt=jnp.float64(0.1))
    state = ipd_init(cp)
    es = [(1.0, -1.0), (2.0, -1.0), (2.0, -1.0), (0.0, -1.0)]
    expected_u = [(0.4, -0.4), (13.2, -0.8), (9.0, -1.2), (-17.5, -1.6)]
    expected_d = [(0.0, 0.0), (5.0, 0.0), (2.5, 0.0), (-8.75, 0.0)]
    for e, u_exp, d_exp in zip(es, expected_u, expected_d):
        u, state = ipd_update(state, jnp.array(e), g, dt=cp.dt)
        np.testing.assert_allclose(u, u_exp, atol=1e-12)
        np.testing.assert_allclose(state.d_prev, d_exp, atol=1e-12)


# --- an independent integrator ------------------------------------------------------------


def _rhs_numpy(t, y, p, tau, d):
    """docs/model.md §2 written again in plain numpy, independently of ductjax.model.plant."""
    X, Y, phi, v, w = y
    theta = 0.5 * np.pi * (1 - np.cos(2 * np.pi * p.arm_frequency * t + p.arm_phase))
    dcm = p.cm_offset + p.tool_mass / p.mass * p.arm_length * np.cos(theta)
    WR, WL = p.track / 2 + dcm, p.track / 2 - dcm
    s = lambda x: np.tanh(x / p.friction_eps)  # noqa: E731
    RR = p.mu_x * p.mass * p.gravity / 2 * s(v + w * WR)
    RL = p.mu_x * p.mass * p.gravity / 2 * s(v - w * WL)
    Mr = p.mu_y * p.mass * p.gravity * p.length / 2 * s(w * p.length / 2) + WR * RR - WL * RL
    dv = ((tau[0] + tau[1]) / p.wheel_radius - RR - RL + d[0] + d[1]) / p.mass
    dw = ((WR * tau[0] - WL * tau[1]) / p.wheel_radius - Mr + WR * d[0] - WL * d[1]) / p.inertia
    return [v * np.cos(phi), v * np.sin(phi), w, dv, dw]


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_closed_loop_against_solve_ivp(controller):
    """The closed loop, with the plant integrated by scipy's DOP853 at tight tolerances and
    the torques held per control period, agrees with the RK4 rollout."""
    from scipy.integrate import solve_ivp

    plant = PlantParams(arm_frequency=0.4, cm_offset=0.01)
    path = PaperSine(period=8.0, amplitude=0.3)  # a tight path so that the loop works hard
    n, dt = 300, 0.01
    grid = TimeGrid(n_steps=n, dt=dt, substeps=10, trace_every=1)
    key = jax.random.key(3)
    ctrl = CONTROLLERS[controller]
    cp = _cparams(plant)
    p64, path64 = cast(plant, F64), cast(path, F64)
    _, sig = jax.jit(lambda: rollout(p64, ctrl, cp, path64, key, grid))()
    forces = np.asarray(disturbance_sequence(p64, key, n))

    step = jax.jit(lambda cs, obs, t: ctrl.step(cs, obs, path64.sample(t), cp))
    y = np.array([sig.X[0], sig.Y[0], sig.phi[0], sig.v[0], sig.omega[0]])
    cstate = ctrl.init(cp)
    states = []
    for k in range(n):
        t = k * dt
        states.append(y)
        tau, cstate, _ = step(cstate, PlantState(*map(jnp.float64, y)), jnp.float64(t))
        sol = solve_ivp(
            _rhs_numpy,
            (t, t + dt),
            y,
            method="DOP853",
            rtol=1e-11,
            atol=1e-13,
            args=(plant, np.asarray(tau), forces[k]),
        )
        y = sol.y[:, -1]
    states = np.array(states)
    rk4 = np.stack([sig.X, sig.Y, sig.phi, sig.v, sig.omega], axis=1)
    err = np.max(np.abs(rk4 - states), axis=0)
    # RK4 at h = 1 ms is accurate to ~1e-6 here; most of it comes from the zero crossings of
    # the yaw rate, where tanh(x/eps) is stiff.
    assert np.all(err < np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5])), err
    assert np.ptp(rk4[:, 4]) > 0.1  # the run really turns


def test_cm_shift_range():
    """dCM(t) = delta0 + (m_b/m) l cos(theta), theta in [0, pi]: it spans +-(m_b/m) l."""
    p = cast(PlantParams(), F64)
    t = jnp.linspace(0.0, 4.0, 4001)
    dcm = jax.vmap(lambda s: cm_shift(p, s))(t)
    amp = 1.777 / 7.823 * 0.2
    np.testing.assert_allclose([float(dcm.max()), float(dcm.min())], [amp, -amp], rtol=1e-6)
    np.testing.assert_allclose(float(dcm[0]), amp, rtol=1e-12)  # theta(0) = 0
