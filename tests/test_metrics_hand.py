"""Every metric of docs/model.md against numbers worked by hand on short, known trajectories.

The accumulator is fed directly (accumulator_init / accumulate / finalize, eagerly, no jit),
so each expected value below is a plain numpy expression over the same few samples. The
steady-state window is checked on horizons with N divisible by 3 (where 3k = 2N falls on a
sample) and not; the torques are mostly negative, so that the largest magnitude and the
largest signed value differ. The status codes, set by the rollout, are checked on rollouts
that diverge or go non-finite on purpose.
"""

from fractions import Fraction
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.model import metrics as M
from ductjax.model.controllers import CONTROLLERS, ControlInfo
from ductjax.model.params import ControllerParams, Gains, PlantParams, TimeGrid, cast
from ductjax.model.reference import PaperSine
from ductjax.model.rollout import rollout

F64 = jnp.float64
DT = 0.01


def _trajectory(n: int) -> dict[str, np.ndarray]:
    """A short trajectory of n control steps: fixed, irregular values (no pattern that a
    wrong index or sign could reproduce by chance)."""
    k = np.arange(n, dtype=np.float64)
    e_pos = 0.01 * (1.0 + k) + 0.003 * (k % 4)  # largest near the end but not at k = N-1
    e_pos[n - 2] += 0.05  # the maximum is at k = N-2, not at the final sample
    ephi = 0.02 * np.cos(1.3 * k) - 0.004
    ev = -0.03 + 0.011 * np.sin(0.7 * k)
    ew = 0.05 * np.sin(2.1 * k + 0.4)
    # mostly negative torques whose largest magnitude (-1.9, on tau_L) exceeds the largest
    # signed value (0.7) and sits on the left side
    tau_R = -0.4 - 0.1 * k
    tau_R[1] = 0.7
    tau_L = -0.2 * np.ones(n)
    tau_L[n // 2] = -1.9
    saturated = (k % 3) == 1
    return dict(e_pos=e_pos, ephi=ephi, ev=ev, ew=ew, tau_R=tau_R, tau_L=tau_L, saturated=saturated)


def _accumulate(tr: dict[str, np.ndarray], dt: float = DT) -> M.Metrics:
    n = len(tr["e_pos"])
    acc = M.accumulator_init(F64)
    for k in range(n):
        acc = M.accumulate(
            acc,
            jnp.int32(k),
            F64(tr["e_pos"][k]),
            ephi=F64(tr["ephi"][k]),
            ev=F64(tr["ev"][k]),
            ew=F64(tr["ew"][k]),
            tau=jnp.array([tr["tau_R"][k], tr["tau_L"][k]], F64),
            n_steps=n,
            saturated=jnp.bool_(tr["saturated"][k]),
        )
    return M.finalize(acc, n, F64(dt))


def _ss_first(n: int) -> int:
    """First k with t_k >= 2T/3, i.e. k dt >= (2/3) N dt, in exact rational arithmetic."""
    return next(k for k in range(n) if Fraction(k) >= Fraction(2 * n, 3))


def _by_hand(tr: dict[str, np.ndarray], dt: float = DT) -> dict[str, float]:
    e = tr["e_pos"]
    n = len(e)
    ss = e[_ss_first(n) :]
    return dict(
        pos_rms=np.sqrt(np.sum(e**2) / n),
        pos_max=np.max(e),
        pos_ss=np.sum(ss) / len(ss),
        pos_final=e[-1],
        heading_rms=np.sqrt(np.mean(tr["ephi"] ** 2)),
        vel_rms=np.sqrt(np.mean(tr["ev"] ** 2)),
        omega_rms=np.sqrt(np.mean(tr["ew"] ** 2)),
        effort=np.sum(tr["tau_R"] ** 2 + tr["tau_L"] ** 2) * dt,
        tau_peak=np.max(np.abs(np.concatenate([tr["tau_R"], tr["tau_L"]]))),
        sat_fraction=np.count_nonzero(tr["saturated"]) / n,
    )


@pytest.mark.parametrize("n", [6, 9, 10, 11, 12])
def test_every_metric_against_numpy(n):
    tr = _trajectory(n)
    m = _accumulate(tr)
    want = _by_hand(tr)
    for name, value in want.items():
        np.testing.assert_allclose(float(getattr(m, name)), value, rtol=1e-14, atol=0, err_msg=name)
    assert int(m.status) == M.STATUS_OK
    assert set(want) | {"status"} == set(M.METRIC_NAMES)  # no metric left unchecked


def test_steady_state_window_when_3k_equals_2n():
    """N = 9: t_k >= 2T/3 starts exactly at k = 6, so pos_ss = (e_6 + e_7 + e_8) / 3.
    Starting one sample late would give (e_7 + e_8) / 3."""
    e = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    tr = _trajectory(9) | {"e_pos": e}
    assert M.ss_start(9) == 6
    assert float(_accumulate(tr).pos_ss) == pytest.approx((0.6 + 0.7 + 0.8) / 3, abs=1e-15)


@pytest.mark.parametrize(
    "n, first",
    [(3, 2), (6, 4), (9, 6), (10, 7), (11, 8), (12, 8), (300, 200), (6000, 4000), (6001, 4001)],
)
def test_ss_start_is_the_first_sample_of_the_last_third(n, first):
    assert M.ss_start(n) == first == _ss_first(n)


def test_tau_peak_is_the_largest_magnitude_not_the_largest_signed_torque():
    tr = _trajectory(9)
    tr["tau_R"][:] = -np.arange(1.0, 10.0) * 0.25  # every torque negative, down to -2.25
    tr["tau_L"][:] = -0.1
    m = _accumulate(tr)
    assert float(m.tau_peak) == 2.25
    # one positive torque smaller in magnitude than the negative peak changes nothing
    tr["tau_L"][3] = 1.5
    assert float(_accumulate(tr).tau_peak) == 2.25


def test_effort_uses_both_sides_and_dt():
    tr = _trajectory(6)
    tr["tau_R"][:] = [1.0, -2.0, 0.0, 0.0, 0.0, 0.0]
    tr["tau_L"][:] = [0.0, 0.0, -3.0, 0.0, 0.0, 0.5]
    assert float(_accumulate(tr, dt=0.02).effort) == pytest.approx(
        (1 + 4 + 9 + 0.25) * 0.02, rel=1e-15
    )


def test_saturation_is_not_counted_unless_passed():
    """``saturated`` defaults to False: a caller without a torque limit counts none."""
    acc = M.accumulator_init(F64)
    for k in range(3):
        acc = M.accumulate(
            acc,
            jnp.int32(k),
            F64(0.1),
            ephi=F64(0.0),
            ev=F64(0.0),
            ew=F64(0.0),
            tau=jnp.array([9.0, -9.0], F64),
            n_steps=3,
        )
    assert float(M.finalize(acc, 3, F64(DT)).sat_fraction) == 0.0


def test_effort_of_a_numpy_torque():
    """A plain numpy tau [2] (JAX clamps an out-of-range index, numpy does not, so this also
    pins the index of each side)."""
    acc = M.accumulate(
        M.accumulator_init(F64),
        0,
        0.1,
        ephi=0.0,
        ev=0.0,
        ew=0.0,
        tau=np.array([-3.0, 2.0]),
        n_steps=1,
    )
    m = M.finalize(acc, 1, F64(0.5))
    assert float(m.effort) == (9.0 + 4.0) * 0.5 and float(m.tau_peak) == 3.0


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_accumulator_is_in_the_study_dtype(dtype):
    """A float32 study keeps float32 sums (a float64 zero would promote the scan carry)."""
    acc = M.accumulator_init(dtype)
    assert all(x.dtype == dtype and x.shape == () for x in acc[:-1])


def test_finalize_passes_status_through():
    acc = M.accumulator_init(F64)
    assert int(acc.status) == M.STATUS_OK and acc.status.dtype == jnp.int8
    for s in (M.STATUS_NONFINITE, M.STATUS_DIVERGED):
        assert int(M.finalize(acc._replace(status=jnp.int8(s)), 3, F64(DT)).status) == s


def test_accumulator_starts_from_zero():
    acc = M.accumulator_init(F64)
    assert all(float(x) == 0.0 for x in acc[:-1])
    # a zero error everywhere gives zero metrics, with no NaN from sqrt at 0
    tr = {k: np.zeros(9) for k in ("e_pos", "ephi", "ev", "ew", "tau_R", "tau_L")}
    tr["saturated"] = np.zeros(9, bool)
    m = _accumulate(tr)
    assert all(float(getattr(m, k)) == 0.0 for k in M.METRIC_NAMES)


def test_safe_sqrt_value_and_gradient():
    x = jnp.array([0.0, 1e-300, 0.25, 4.0], F64)
    np.testing.assert_array_equal(M.safe_sqrt(x), np.sqrt(np.asarray(x)))
    g = jax.vmap(jax.grad(M.safe_sqrt))(x)
    assert float(g[0]) == 0.0
    np.testing.assert_allclose(g[2:], 0.5 / np.sqrt(np.asarray(x[2:])), rtol=1e-15)


# --- the rollout: its signals and its status codes -----------------------------------------


def _cparams(plant: PlantParams) -> ControllerParams:
    return ControllerParams(gains=cast(Gains(), F64), model=cast(plant, F64), dt=F64(DT))


def _roll(controller, plant: PlantParams, n: int):
    """A rollout of n samples keeping every sample's signals (trace_every = 1)."""
    grid = TimeGrid(n_steps=n, dt=DT, substeps=2, trace_every=1)
    path = cast(PaperSine(period=4.0, amplitude=0.3), F64)
    p = cast(plant, F64)
    return jax.jit(lambda: rollout(p, controller, _cparams(plant), path, jax.random.key(1), grid))()


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_rollout_metrics_are_those_of_its_own_signals(name):
    """The metrics of a rollout equal numpy over the signals it records at every sample
    (N = 90, divisible by 3, and a torque limit that the loop hits)."""
    plant = PlantParams(tau_max=0.5, cm_offset=0.02)
    n = 90
    m, sig = _roll(CONTROLLERS[name], plant, n)
    tau = np.stack([sig.tau_R, sig.tau_L])
    tr = dict(
        e_pos=np.hypot(sig.ex, sig.ey),
        ephi=np.asarray(sig.ephi),
        ev=np.asarray(sig.ev),
        ew=np.asarray(sig.eomega),
        tau_R=tau[0],
        tau_L=tau[1],
        saturated=np.any(np.abs(tau) >= plant.tau_max, axis=0),
    )
    want = _by_hand(tr)
    assert 0 < want["sat_fraction"] < 1, "the loop should hit the limit at some samples only"
    assert np.min(tau) < 0 < np.max(tau)
    for k, v in want.items():
        np.testing.assert_allclose(float(getattr(m, k)), v, rtol=1e-12, atol=1e-15, err_msg=k)
    assert int(m.status) == M.STATUS_OK


def _scheduled_step(k, obs, ref, params):
    """A controller step that applies ``gains.k1`` [N m] to both wheels at samples
    k < ``gains.k2`` and NaN from then on, and commands the reference velocities."""
    tau = jnp.where(k >= params.gains.k2, jnp.nan, params.gains.k1) * jnp.ones(2, F64)
    return tau, k + 1, ControlInfo(vc1=ref.v, vc2=ref.omega)


# duck-typed: the rollout reads only ``init`` and ``step``
_SCHEDULED = SimpleNamespace(init=lambda params: jnp.int32(0), step=_scheduled_step)


@jax.jit
def _roll_scheduled(level, nan_from):
    """One compiled 100-sample rollout of :data:`_SCHEDULED` for every status test."""
    plant = PlantParams()
    cp = ControllerParams(gains=Gains(k1=level, k2=nan_from), model=cast(plant, F64), dt=F64(DT))
    grid = TimeGrid(n_steps=100, dt=DT, substeps=2, trace_every=1)
    path = cast(PaperSine(period=4.0, amplitude=0.3), F64)
    return rollout(cast(plant, F64), _SCHEDULED, cp, path, jax.random.key(1), grid)


def test_a_diverging_rollout_gets_status_2_and_stays_finite():
    """A full-forward torque drives the robot away from the reference: e_pos passes 1 m."""
    m, sig = _roll_scheduled(F64(5.0), F64(1e9))
    e = np.hypot(sig.ex, sig.ey)
    first = int(np.argmax(e > M.DIVERGENCE_LIMIT))
    assert e[first] > 1.0 and np.all(e[:first] <= 1.0) and 0 < first < 80
    assert int(m.status) == M.STATUS_DIVERGED
    # the state is frozen from the step at `first` on, so the signals stop changing
    assert np.all(np.asarray(sig.X)[first:] == np.asarray(sig.X)[first])
    assert all(np.isfinite(float(getattr(m, k))) for k in M.METRIC_NAMES)
    assert float(m.pos_max) == pytest.approx(np.max(e), rel=1e-12)


def test_a_nan_torque_gives_status_1_and_a_frozen_finite_state():
    m, sig = _roll_scheduled(F64(0.01), F64(4.0))
    assert int(m.status) == M.STATUS_NONFINITE
    assert np.all(np.isfinite(np.asarray(sig.X)))
    assert np.all(np.asarray(sig.X)[5:] == np.asarray(sig.X)[4])  # frozen from the NaN on
    assert np.asarray(sig.X)[4] != np.asarray(sig.X)[3]  # but not before
    assert np.isfinite(float(m.pos_rms)) and np.isfinite(float(m.pos_max))
    assert float(m.pos_max) < M.DIVERGENCE_LIMIT


def test_a_rollout_that_diverges_then_goes_nan_keeps_status_2():
    m, _ = _roll_scheduled(F64(5.0), F64(90.0))
    assert int(m.status) == M.STATUS_DIVERGED
