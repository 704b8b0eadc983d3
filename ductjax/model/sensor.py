"""Sensor noise (``[sensor]``, off by default): what the controller measures at control step k.

    obs_k = s(t_k) + (sigma_xy n_X, sigma_xy n_Y, sigma_phi n_phi, sigma_v n_v, sigma_omega n_omega)

with n ~ N(0, 1) independent, drawn afresh at every control step. The metrics and the plant
use the true state s; only the controller sees obs.

Keys: the noise of a trajectory comes from ``noise_key(key) = fold_in(key, NOISE_STREAM)``,
where ``key`` is its disturbance key, and the draw of step k from ``fold_in(noise_key, k)``.
The brush forces use ``fold_in(key, k)`` with k < N <= 2^31, so no control step reaches
NOISE_STREAM: turning noise on leaves the brush forces unchanged, the noise depends only on
(seed, sample index), and both controllers of a sample see the same draws.
"""

from __future__ import annotations

from typing import Any

from ductjax.base.lazyjax import jax, jnp
from ductjax.model.params import SensorParams
from ductjax.model.plant import PlantState

__all__ = ["NOISE_STREAM", "noise_key", "sensor_noise", "measure", "noise_sequence"]

NOISE_STREAM = 2**32 - 1  # fold_in index of the noise stream within a disturbance key


def noise_key(key: Any) -> Any:
    """The trajectory's noise key, derived from its disturbance key."""
    return jax.random.fold_in(key, NOISE_STREAM)


def sensor_noise(sensor: SensorParams, nkey: Any, k: Any) -> PlantState:
    """The noise added at control step k, one value per state component [m, m, rad, m/s,
    rad/s]."""
    dtype = jnp.result_type(sensor.sigma_xy)
    # Drawn in float32 whatever the study dtype, like the brush forces (disturbance.py), so
    # that float32 and float64 studies see the same noise.
    n = jax.random.normal(jax.random.fold_in(nkey, k), (5,), jnp.float32).astype(dtype)
    return PlantState(
        X=sensor.sigma_xy * n[0],
        Y=sensor.sigma_xy * n[1],
        phi=sensor.sigma_phi * n[2],
        v=sensor.sigma_v * n[3],
        omega=sensor.sigma_omega * n[4],
    )


def measure(sensor: SensorParams | None, s: PlantState, nkey: Any, *, k: Any) -> PlantState:
    """The controller's observation of the true state s at control step k; s itself if ``sensor``
    is None (noise off, decided statically)."""
    if sensor is None:
        return s
    noise = sensor_noise(sensor, nkey, k)
    return PlantState(*(x + e for x, e in zip(s, noise)))


def noise_sequence(sensor: SensorParams, key: Any, n_steps: int) -> PlantState:
    """The noise of control steps 0..n_steps-1 (fields [n_steps]) for disturbance key
    ``key``: the values the rollout draws one by one."""
    nkey = noise_key(key)
    return jax.vmap(lambda k: sensor_noise(sensor, nkey, k))(jnp.arange(n_steps))
