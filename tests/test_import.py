"""No surprises on import (docs/model.md §5, "Configuring JAX"): ``import ductjax`` changes no
JAX setting, every computation refuses to run without float64, ``ductjax.configure()`` is the
opt-in and gives the command line's bits. Every check runs in a fresh process, since the
conftest has already configured this one."""

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py

from ductjax.base import cache

ROOT = Path(__file__).resolve().parents[1]
CORES = len(os.sched_getaffinity(0))

STUDY = """\
[study]
name = "imp"
n_samples = 10
chunk_size = 8
trace_samples = 1
trace_every = 10
[time]
horizon = 1.0
"""


def _env(**extra: str) -> dict:
    """This environment without any of the user's own JAX choices."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    return env | {"PYTHONPATH": str(ROOT)} | extra


def _python(code: str, *args: str, **env: str) -> subprocess.CompletedProcess:
    r = subprocess.run(
        [sys.executable, "-c", code, *map(str, args)],
        env=_env(**env),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def test_import_changes_no_jax_setting():
    """Neither the package nor any of its modules (the command line's plugins included)
    changes a JAX setting, and JAX keeps its own default device count."""
    r = _python(
        """
import importlib, pkgutil
import jax
before = dict(jax.config.values)
import ductjax
for m in pkgutil.walk_packages(ductjax.__path__, "ductjax."):
    if m.name.startswith(("ductjax.engine._peers", "ductjax.__main__")):
        continue
    try:
        importlib.import_module(m.name)
    except ModuleNotFoundError as exc:  # an optional extra that is not installed
        print("skipped", m.name, exc.name)
from ductjax.commands import build_parser
build_parser()
after = dict(jax.config.values)
changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
print("changed", changed)
print("x64", jax.config.jax_enable_x64)
print("devices", len(jax.local_devices()))
"""
    )
    out = r.stdout.splitlines()
    assert "changed []" in out, r.stdout
    assert "x64 False" in out, r.stdout
    assert "devices 1" in out, r.stdout  # JAX's default on CPU without flags


def test_without_x64_every_entry_point_raises_precision_error(tmp_path):
    """With x64 off, each computing entry point raises PrecisionError (a RuntimeError) naming
    ductjax.configure, before anything is written."""
    (tmp_path / "s.toml").write_text(STUDY)
    r = _python(
        """
import sys
from pathlib import Path
import numpy as np
import jax
import ductjax
from ductjax.engine import autodiff, montecarlo as mc
from ductjax.model.params import ControllerParams, Gains, PlantParams, TimeGrid
from ductjax.model.reference import PaperSine

tmp = Path(sys.argv[1])
cfg = ductjax.load_study(tmp / "s.toml")
assert issubclass(ductjax.PrecisionError, RuntimeError)
calls = {
    "simulate": lambda: ductjax.simulate(cfg, tmp / "a.h5"),
    "run_study": lambda: ductjax.run_study(cfg, tmp / "b.h5", progress=False),
    "run_samples": lambda: mc.run_samples(cfg, "backstepping", np.arange(3)),
    "evaluate": lambda: mc.evaluate(cfg, "backstepping", {}, disturbance_keys=None),
    "draw_samples": lambda: mc.draw_samples(cfg, np.arange(3)),
    "rollout": lambda: ductjax.rollout(
        PlantParams(), ductjax.CONTROLLERS["backstepping"],
        ControllerParams(gains=Gains(), model=PlantParams(), dt=0.01), PaperSine(), None,
        TimeGrid(n_steps=3, dt=0.01, substeps=1, trace_every=1)),
    "jit rollout": lambda: jax.jit(lambda k: ductjax.rollout(
        PlantParams(), ductjax.CONTROLLERS["backstepping"],
        ControllerParams(gains=Gains(), model=PlantParams(), dt=0.01), PaperSine(), k,
        TimeGrid(n_steps=3, dt=0.01, substeps=1, trace_every=1)))(jax.random.key(0)),
    "autodiff.batch_metrics": lambda: autodiff.batch_metrics(None, None, ()),
    "autodiff.batch_pullback": lambda: autodiff.batch_pullback(None, None, ()),
}
for name, call in calls.items():
    try:
        call()
    except ductjax.PrecisionError as exc:
        assert "ductjax.configure()" in str(exc) and "float64" in str(exc), str(exc)
        print("raised", name)
    else:
        print("ran", name)
print("written", sorted(p.name for p in tmp.iterdir()))
""",
        tmp_path,
    )
    out = r.stdout.splitlines()
    for name in (
        "simulate",
        "run_study",
        "run_samples",
        "evaluate",
        "draw_samples",
        "rollout",
        "jit rollout",
        "autodiff.batch_metrics",
        "autodiff.batch_pullback",
    ):
        assert f"raised {name}" in out, r.stdout
    assert "written ['s.toml']" in out, r.stdout


def test_float32_studies_need_x64_too(tmp_path):
    """One rule: a float32 study is refused as well (the engine casts explicitly)."""
    r = _python(
        """
import ductjax
cfg = ductjax.load_study({"study": {"name": "f", "dtype": "float32"}, "time": {"horizon": 1.0}})
try:
    ductjax.simulate(cfg, __import__("sys").argv[1])
except ductjax.PrecisionError:
    print("refused")
""",
        tmp_path / "f.h5",
    )
    assert r.stdout.split() == ["refused"], r.stdout


def test_configure_gives_float64_and_the_command_lines_bits(tmp_path, assert_bitwise_equal):
    """After ductjax.configure() a study in Python is float64 on one device per core and
    bitwise the command line's, which configures itself the same way. The Python process
    turns on the command line's compilation cache, the test session's folder, so that the
    command compiles only where its programs differ from the library's."""
    study = tmp_path / "s.toml"
    study.write_text(STUDY)
    session = cache.cache_dir()
    env = {"DUCTJAX_CACHE_DIR": "none" if session is None else str(session)}
    r = _python(
        """
import sys
import jax
import ductjax
from ductjax.base import cache
ductjax.configure()
cache.enable()
ductjax.run_study(sys.argv[1], out=sys.argv[2], progress=False)
print("devices", len(jax.local_devices()))
res = ductjax.open_results(sys.argv[2])
print("dtypes", sorted({str(v.dtype) for k, v in res.metrics["backstepping"].items() if k != "status"}))
""",
        study,
        tmp_path / "lib.h5",
        **env,
    )
    out = r.stdout.splitlines()
    assert f"devices {CORES}" in out, r.stdout
    assert "dtypes ['float64']" in out, r.stdout
    cli = subprocess.run(
        [sys.executable, "-m", "ductjax", "run", str(study), "--out", str(tmp_path / "cli.h5")]
        + ["--no-report", "--quiet"],
        env=_env(**env),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert cli.returncode == 0, cli.stderr[-3000:]
    with h5py.File(tmp_path / "cli.h5") as f:
        assert int(f.attrs["devices"]) == CORES  # the command line's own device count
        assert f["metrics/backstepping/pos_rms"].dtype == "float64"
    assert_bitwise_equal(tmp_path / "lib.h5", tmp_path / "cli.h5")


def test_configure_after_the_backend_started_warns_once():
    """Too late for the device count: a warning, once, and the count stays; x64 still on."""
    r = _python(
        """
import warnings
import jax, jax.numpy as jnp
jnp.zeros(1).block_until_ready()  # the backend is up
import ductjax
want = len(jax.devices("cpu")) + 1
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    ductjax.configure(cpu_devices=want)
    ductjax.configure(cpu_devices=want)
msgs = [str(x.message) for x in w]
print("warnings", len(msgs))
print("names the count", "device" in msgs[0] and "stay" in msgs[0])
print("x64", jax.config.jax_enable_x64)
print("devices", len(jax.local_devices()), want - 1)
"""
    )
    out = r.stdout.splitlines()
    assert "warnings 1" in out, r.stdout
    assert "names the count True" in out, r.stdout
    assert "x64 True" in out, r.stdout
    n = out[-1].split()
    assert n[1] == n[2], r.stdout


def test_configure_keeps_the_users_device_count():
    """JAX_NUM_CPU_DEVICES (or XLA_FLAGS) chosen by the user wins over one per core; a
    second configure() once the backend is up, with the count it has, says nothing."""
    r = _python(
        """
import warnings
import jax
import ductjax
ductjax.configure()
print("devices", len(jax.local_devices()))
with warnings.catch_warnings():
    warnings.simplefilter("error")
    ductjax.configure()
print("again ok")
""",
        JAX_NUM_CPU_DEVICES="3",
    )
    assert r.stdout.split() == ["devices", "3", "again", "ok"], r.stdout


#: the public API as the package imported it eagerly: name -> the module that defines it
PUBLIC = {
    "CONTROLLERS": "ductjax.model.controllers",
    "ControlInfo": "ductjax.model.controllers.base",
    "Controller": "ductjax.model.controllers.base",
    "ControllerParams": "ductjax.model.params",
    "Gains": "ductjax.model.params",
    "GainSet": "ductjax.model.params",
    "METRIC_NAMES": "ductjax.model.metrics",
    "Metrics": "ductjax.model.metrics",
    "PATHS": "ductjax.model.reference",
    "PrecisionError": "ductjax.base.jaxsetup",
    "PlantParams": "ductjax.model.params",
    "PlantState": "ductjax.model.plant",
    "RefSample": "ductjax.model.reference",
    "Results": "ductjax.store",
    "ResultsError": "ductjax.store",
    "SIGNAL_NAMES": "ductjax.model.rollout",
    "SensorParams": "ductjax.model.params",
    "Signals": "ductjax.model.rollout",
    "StudyConfig": "ductjax.model.config",
    "StudyError": "ductjax.model.config",
    "TimeGrid": "ductjax.model.params",
    "configure": "ductjax.base.jaxsetup",
    "load_study": "ductjax.model.config",
    "open_results": "ductjax.store",
    "require_x64": "ductjax.base.jaxsetup",
    "rollout": "ductjax.model.rollout",
    "run_study": "ductjax.analysis.study",
    "simulate": "ductjax.analysis.study",
}


def test_import_ductjax_imports_no_jax_and_keeps_its_public_api():
    """``import ductjax`` is cheap (its names are imported on first use), and each public
    name is the object its module defines; ``ductjax.rollout`` is the function, also once the
    module that defines it (``ductjax.model.rollout``) is imported."""
    r = _python(
        """
import importlib, json, sys
import ductjax
print("heavy", sorted(m for m in ("jax", "numpy", "h5py", "matplotlib") if m in sys.modules))
print("all", json.dumps(sorted(ductjax.__all__)))
import ductjax.model.rollout
from ductjax import rollout
same = {}
for name, module in json.loads(sys.argv[1]).items():
    obj = getattr(importlib.import_module(module), name)
    value = getattr(ductjax, name)
    # METRIC_NAMES is computed from the metric declarations at each access: equal, not same
    same[name] = (value is obj or (name == "METRIC_NAMES" and value == obj)) and name in dir(ductjax)
print("same", json.dumps(same))
print("rollout", rollout is ductjax.rollout is sys.modules["ductjax.model.rollout"].rollout)
try:
    ductjax.no_such_name
except AttributeError as exc:
    print("missing", exc)
""",
        json.dumps(PUBLIC),
    )
    out = dict(line.split(" ", 1) for line in r.stdout.splitlines())
    assert out["heavy"] == "[]", r.stdout
    assert json.loads(out["all"]) == sorted(PUBLIC)
    assert json.loads(out["same"]) == dict.fromkeys(PUBLIC, True)
    assert out["rollout"] == "True"
    assert "no_such_name" in out["missing"]
