"""One controller step against the equations of docs/model.md written again in plain numpy.

Eager calls, no rollout and no jit, so that these run in a second: the tracking error
(eq. 12), the velocity command and its derivative (eq. 13), the backstepping input (eq. 14),
the computed torque with the nominal model (eq. 9) and the I-PD increment (eq. 15), on
states chosen so that no term vanishes (k3 != 0, a wide friction_eps so that the smoothed
signs are not saturated, a heading error across the +-pi wrap).
"""

import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.model.controllers import CONTROLLERS
from ductjax.model.params import ControllerParams, Gains, PlantParams, cast
from ductjax.model.plant import PlantState
from ductjax.model.reference import RefSample

F64 = jnp.float64
GAINS = Gains(k1=9.0, k2=40.0, k3=1.7, k4=20.0, kp=12.0, Ti=2.3, Td=3.0, eta=0.1)
MODEL = PlantParams(friction_eps=0.3, mu_y=0.4)
DT = 0.01

# (measured state (X, Y, phi, v, omega), reference (X, Y, phi, v, omega, dv, domega))
CASES = {
    "ahead_left": ((0.10, -0.05, 0.30, 0.12, -0.20), (0.15, 0.02, 0.45, 0.10, 0.05, 0.02, -0.03)),
    "across_pi": ((1.00, 0.40, -3.00, 0.05, 0.30), (0.97, 0.43, 3.00, 0.11, -0.10, -0.04, 0.06)),
}


def _np_error(s, r):
    X, Y, phi, v, w = s
    Xr, Yr, phir, vr, wr, _, _ = r
    c, sn = np.cos(phi), np.sin(phi)
    ex = c * (Xr - X) + sn * (Yr - Y)
    ey = -sn * (Xr - X) + c * (Yr - Y)
    ephi = np.angle(np.exp(1j * (phir - phi)))
    return ex, ey, ephi, -v + w * ey + vr * np.cos(ephi), -w * ex + vr * np.sin(ephi), wr - w


def _np_backstepping(s, r, g):
    """(u [2], v_c1, v_c2, (e_x, e_y)) of eqs. 12-14."""
    ex, ey, ep, dex, dey, dep = _np_error(s, r)
    _, _, _, vr, wr, dvr, dwr = r
    vc1 = vr * np.cos(ep) + g.k1 * ex
    vc2 = wr + g.k2 * vr * ey + g.k3 * vr * np.sin(ep)
    dvc1 = dvr * np.cos(ep) - vr * np.sin(ep) * dep + g.k1 * dex
    dvc2 = dwr + g.k2 * (dvr * ey + vr * dey) + g.k3 * (dvr * np.sin(ep) + vr * np.cos(ep) * dep)
    u = np.array([dvc1 + g.k4 * (vc1 - s[3]), dvc2 + g.k4 * (vc2 - s[4])])
    return u, vc1, vc2, np.array([ex, ey])


def _np_torque(p, v, w, u):
    """Eq. 9 with the nominal model at W_R = W_L = W/2."""
    hw = p.track / 2
    side = 0.5 * p.mu_x * p.mass * p.gravity
    RR = side * np.tanh((v + w * hw) / p.friction_eps)
    RL = side * np.tanh((v - w * hw) / p.friction_eps)
    Ml = p.mu_y * p.mass * p.gravity * p.length / 2 * np.tanh(w * p.length / 2 / p.friction_eps)
    a = p.wheel_radius / 2 * (p.mass * u[0] + RR + RL)
    b = p.wheel_radius / p.track * (p.inertia * u[1] + Ml + hw * RR - hw * RL)
    return np.array([a + b, a - b])


def _step(name, cstate, s, r):
    cp = ControllerParams(gains=cast(GAINS, F64), model=cast(MODEL, F64), dt=F64(DT))
    ctrl = CONTROLLERS[name]
    if cstate is None:
        cstate = ctrl.init(cp)
    obs = PlantState(*(F64(x) for x in s))
    ref = RefSample(*(F64(x) for x in r))
    return ctrl.step(cstate, obs, ref, cp)


@pytest.mark.parametrize("case", sorted(CASES))
def test_backstepping_step_by_hand(case):
    s, r = CASES[case]
    u, vc1, vc2, _ = _np_backstepping(s, r, GAINS)
    tau, _, info = _step("backstepping", None, s, r)
    np.testing.assert_allclose(tau, _np_torque(MODEL, s[3], s[4], u), rtol=1e-13)
    np.testing.assert_allclose([info.vc1, info.vc2], [vc1, vc2], rtol=1e-13)
    assert np.all(np.abs(u) > 1e-3) and np.all(np.abs(tau) > 1e-3)  # no vanishing term


def test_backstepping_ipd_two_steps_by_hand():
    """Eq. 15 from e_{-1} = e_0, d_{-1} = u_{-1} = 0, over two samples with different e."""
    (s0, r0), (s1, r1) = CASES["ahead_left"], CASES["across_pi"]
    g = GAINS
    beta = g.Td / (DT + g.eta * g.Td)
    e_prev, d_prev, u_prev = None, np.zeros(2), np.zeros(2)
    cstate = None
    for s, r in ((s0, r0), (s1, r1)):
        u_bs, vc1, vc2, e = _np_backstepping(s, r, g)
        de = np.zeros(2) if e_prev is None else e - e_prev
        dd = (g.eta * beta - 1.0) * d_prev + beta * de
        u_pid = u_prev + g.kp * (de + DT / g.Ti * e + dd)
        e_prev, d_prev, u_prev = e, d_prev + dd, u_pid
        tau, cstate, info = _step("backstepping_ipd", cstate, s, r)
        np.testing.assert_allclose(tau, _np_torque(MODEL, s[3], s[4], u_bs + u_pid), rtol=1e-12)
        np.testing.assert_allclose([info.vc1, info.vc2], [vc1, vc2], rtol=1e-13)
        assert np.all(np.abs(u_pid) > 1e-3)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_step_keeps_its_state_layout(name):
    """A step returns a finite torque [2] and a state of the layout it was given, so that
    the state can be the carry of the rollout's scan."""
    import jax

    s, r = CASES["ahead_left"]
    cs0 = _step(name, None, s, r)[1]
    tau, cs1, _ = _step(name, cs0, *CASES["across_pi"])
    assert np.shape(tau) == (2,) and np.all(np.isfinite(tau))
    assert jax.tree_util.tree_structure(cs1) == jax.tree_util.tree_structure(cs0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_ipd_state_is_in_the_study_dtype(dtype):
    """The I-PD memory takes the dtype of dt, so a float32 study stays float32 in the scan
    carry (a float64 zero would silently promote every later sample)."""
    from ductjax.model.controllers.backstepping_ipd import ipd_init

    cp = ControllerParams(gains=cast(GAINS, dtype), model=cast(MODEL, dtype), dt=dtype(DT))
    state = ipd_init(cp)
    for leaf in (state.e_prev, state.d_prev, state.u_prev):
        assert leaf.dtype == dtype and leaf.shape == (2,) and not np.any(leaf)
    assert not bool(state.started)


def test_computed_torque_of_a_numpy_input():
    """Eq. 9 on a plain numpy u [2] (JAX clamps an out-of-range index, numpy does not, so
    this also pins the index of each channel)."""
    from ductjax.model.controllers.backstepping import computed_torque

    s = CASES["ahead_left"][0]
    u = np.array([0.7, -1.3])
    tau = computed_torque(cast(MODEL, F64), PlantState(*(F64(x) for x in s)), u)
    np.testing.assert_allclose(tau, _np_torque(MODEL, s[3], s[4], u), rtol=1e-13)
