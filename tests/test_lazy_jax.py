"""The model layer imports JAX at its first computation (ductjax.base.lazyjax): a study file
is read with the model's classes and no JAX, and the classes are pytrees once JAX is imported,
whoever imports it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_FRESH = """
import dataclasses, math, sys
from ductjax.model import config, metrics, params, reference, trig
cfg = config.load_study(sys.argv[1])
print("BEFORE", "jax" in sys.modules)
import jax
data = [f.name for f in dataclasses.fields(params.PlantParams) if not params.is_static(f)]
assert len(jax.tree_util.tree_leaves(cfg.plant)) == len(data)  # registered: a leaf per field
gains = cfg.gains_of(cfg.controller_names[0])
assert jax.tree_util.tree_leaves(gains) == [gains[k] for k in gains.names]
m = metrics.Metrics({n: float(i) for i, n in enumerate(metrics.names())})
assert jax.tree_util.tree_leaves(m) == [float(i) for i in range(len(metrics.names()))]
assert len(jax.tree_util.tree_leaves(cfg.reference)) >= 1  # a path is a pytree of its numbers
assert isinstance(trig.sincos, jax.custom_jvp)
jax.config.update("jax_enable_x64", True)
d = float(jax.grad(trig.sin)(0.3))
assert abs(d - math.cos(0.3)) < 1e-15, d
print("AFTER ok")
"""


def test_the_model_reads_a_study_without_jax_and_its_classes_are_pytrees_after():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    r = subprocess.run(
        [sys.executable, "-c", _FRESH, str(ROOT / "studies/paper_mc.toml")],
        env=env | {"PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["BEFORE", "False", "AFTER", "ok"]
