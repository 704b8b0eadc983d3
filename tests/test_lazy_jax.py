"""The model layer imports JAX at its first computation (ductjax.base.lazyjax): a study file
is read with the model's classes and no JAX, and the classes are pytrees once JAX is imported,
whoever imports it."""

from __future__ import annotations

import copy
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from ductjax.model.params import GainSet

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


_CASES = {
    # a library asks whether JAX is installed before anything imports it
    "find_spec": """
import importlib.util, pkgutil
importlib.util.find_spec("jax"); pkgutil.get_loader("jax")
""",
    # a model module reloaded before JAX (IPython's autoreload): each class once
    "reload": """
import importlib
importlib.reload(metrics); importlib.reload(trig); importlib.reload(params)
""",
}

_CHECK = """
import dataclasses, sys
from ductjax.model import metrics, params, trig
{case}
print("BEFORE", "jax" in sys.modules)
import jax
data = [f.name for f in dataclasses.fields(params.PlantParams) if not params.is_static(f)]
assert len(jax.tree_util.tree_leaves(params.PlantParams())) == len(data)
m = metrics.Metrics({{n: 1.0 for n in metrics.names()}})
assert len(jax.tree_util.tree_leaves(m)) == len(metrics.names())
assert isinstance(trig.sincos, jax.custom_jvp)
assert not isinstance(trig.sincos.__wrapped__, jax.custom_jvp)
print("AFTER ok")
"""


def _fresh(code: str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    r = subprocess.run(
        [sys.executable, "-c", code],
        env=env | {"PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.parametrize("case", list(_CASES))
def test_the_registrations_run_at_the_real_import(case):
    assert _fresh(_CHECK.format(case=_CASES[case])) == ["BEFORE", "False", "AFTER", "ok"]


def test_a_process_that_blocks_jax_reads_a_study():
    """``sys.modules["jax"] = None`` (JAX not installed, as a test would have it): the study
    file is read all the same; a computation then fails on the import."""
    code = f"""
import sys
sys.modules["jax"] = None
from ductjax.model import config, trig
cfg = config.load_study({str(ROOT / "studies/paper_mc.toml")!r})
try:
    trig.sin(0.3)
except ImportError:
    print("blocked")
"""
    assert _fresh(code) == ["blocked"]


def test_a_gain_set_pickles_and_copies():
    g = GainSet({"k1": 1.5, "eta": 0.25})
    for h in (pickle.loads(pickle.dumps(g)), copy.copy(g), copy.deepcopy(g)):
        assert h == g and h.names == ("k1", "eta") and h.k1 == 1.5
