"""The brush disturbance (docs/model.md §2): d_R, d_L ~ U(-delta, delta) F_p, independent, redrawn at
every control step and held for that period.

The draw of control step k comes from ``fold_in(key, k)``, so a trajectory's disturbance sequence
depends only on its key and never on how trajectories are batched or chunked.
"""

from __future__ import annotations

from typing import Any

from ductjax.base.lazyjax import jax
from ductjax.model.params import PlantParams

__all__ = ["brush_force", "disturbance_sequence"]


def brush_force(p: PlantParams, key: Any, k: Any) -> Any:
    """(d_R, d_L) [N], shape [2], for control step k."""
    dtype = jax.numpy.result_type(p.pressing_force)
    # Drawn in float32 whatever the study dtype, so that float32 and float64 studies see the
    # same brush forces (a float64 draw consumes other random bits); 24 bits of resolution
    # are plenty for a U(-1, 1) force.
    unit = jax.random.uniform(
        jax.random.fold_in(key, k), (2,), jax.numpy.float32, minval=-1.0, maxval=1.0
    )
    return unit.astype(dtype) * (p.disturbance_fraction * p.pressing_force)


def disturbance_sequence(p: PlantParams, key: Any, n_steps: int) -> Any:
    """The whole sequence [n_steps, 2] [N], the same values the rollout draws one by one."""
    return jax.vmap(lambda k: brush_force(p, key, k))(jax.numpy.arange(n_steps))
