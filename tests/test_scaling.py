"""Device calls sized per platform (docs/scaling.md): a sample's metrics do not depend on the
size of the device call it ran in, from 8 samples to the 65,536 of an accelerator's call.

On this CPU the accelerator's call size is forced by raising ``montecarlo.DEVICE_BATCH``; the
program XLA compiles for a batch of 65,536 is the one a GPU run would ask for, so this is
the check that lets a GPU user trust the CPU's bits (XLA's GPU kernels are its own matter).
"""

from __future__ import annotations

import numpy as np
import pytest

from ductjax.engine import montecarlo as mc
from ductjax.model import config as C

N = 65536


@pytest.fixture(scope="module")
def cfg():
    # 5 control steps of 2 substeps: 65,536 trajectories in about a second.
    return C.load_study(
        {
            "study": {"name": "calls", "n_samples": N, "controllers": ["backstepping_ipd"]},
            "time": {"horizon": 0.05, "substeps": 2},
            "uncertainty": {
                "mu_y": {"uniform": [0.3, 0.7]},
                "mass": {"truncated_normal": [1.0, 0.05, 0.9, 1.1]},
            },
        }
    )


def _metrics(cfg, indices: np.ndarray) -> dict[str, np.ndarray]:
    keys, draws = mc._study_draws(mc.prepare(cfg), indices)
    met, _ = mc.evaluate(cfg, "backstepping_ipd", draws, disturbance_keys=keys)
    return {k: np.asarray(v) for k, v in met._asdict().items()}


def test_the_platform_sets_the_largest_call():
    assert mc.device_batch("cpu") == mc.DEVICE_BATCH == 512
    for platform in ("gpu", "cuda", "rocm", "tpu"):
        assert mc.device_batch(platform) == mc.ACCELERATOR_BATCH == N
    # One call of the whole batch when the platform allows it, pieces of <= 512 on a CPU.
    assert mc.piece_size(N, 1, 2, largest=mc.device_batch("gpu")) == N
    assert mc.piece_size(N, 1, 2) == 512


@pytest.mark.parametrize(
    "call", [1024, pytest.param(N, marks=pytest.mark.slow, id="65536")], ids=str
)
def test_calls_of_8_to_65536_samples_give_the_same_bits(cfg, monkeypatch, call):
    """One call of ``call`` samples (twice a CPU's largest in the default run, the 65,536 of
    an accelerator in the slow one, about a minute of CPU) against calls of 8 and 512 (a
    CPU's) on samples drawn from it."""
    monkeypatch.setattr(mc, "DEVICE_BATCH", call)
    whole = _metrics(cfg, np.arange(call))
    assert whole["status"].shape == (call,) and np.all(whole["status"] == 0)
    monkeypatch.undo()
    rng = np.random.default_rng(0)
    for size in (8, 512):
        idx = np.sort(rng.choice(call, size, replace=False))
        part = _metrics(cfg, idx)  # calls of `size` samples
        for k, v in part.items():
            assert v.dtype == whole[k].dtype
            assert v.tobytes() == whole[k][idx].tobytes(), (size, k)
