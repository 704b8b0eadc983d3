"""The ductjax engine as a study runs it: ``montecarlo.evaluate`` (``jit`` of ``vmap`` of the
rollout ``scan``, pieces dispatched over every local device), recording e_pos at the study's
``trace_every`` like ``run_samples``.

The only module of :mod:`ductjax.engine._peers` that imports ductjax (and so JAX).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from . import _model
from ._timing import best_of

__all__ = ["run"]


def run(spec: dict[str, Any], repeat: int = 1, dtype: str = "float64") -> dict[str, Any]:
    """Compile time is the first call (trace, compile, run) minus the best steady call."""
    import jax

    import ductjax
    from ductjax.engine import montecarlo as mc
    from ductjax.model.config import study_from_toml_text
    from ductjax.model.metrics import METRIC_NAMES
    from ductjax.model.rollout import e_pos_only

    ductjax.configure()  # this child process is ours: float64, one CPU device per core
    cfg = study_from_toml_text(spec["study_toml"])
    cfg = dataclasses.replace(cfg, study=dataclasses.replace(cfg.study, dtype=dtype))
    batch = int(spec["batch"])
    draws = {"arm_phase": _model.phases(batch)}
    _, disturbance_keys = mc.sample_keys(cfg.study.seed, np.arange(batch))  # unused: fraction is 0
    grid = mc.time_grid(cfg)

    def call():
        return mc.evaluate(
            cfg, "backstepping", draws, disturbance_keys=disturbance_keys, observe=e_pos_only
        )

    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    wall, (metrics, _) = best_of(call, repeat)
    return {
        "wall_s": wall,
        "compile_s": max(first - wall, 0.0),
        "indices": list(range(batch)),
        "metrics": {
            k: np.asarray(v, np.float64 if k != "status" else np.int8)
            for k, v in zip(METRIC_NAMES, metrics)
        },
        "extra": {
            "jax_backend": jax.default_backend(),
            "devices": jax.local_device_count(),
            "device_batch": mc.DEVICE_BATCH,
            "trace_every": grid.trace_every,
        },
    }
