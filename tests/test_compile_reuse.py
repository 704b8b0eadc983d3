"""One forward program serves every horizon and sample count (docs/model.md §5,
docs/performance.md "One forward program for every horizon"): a second study that differs
from the first in its horizon, sample count, seed, uncertainty range and gains compiles no
forward program, in the same process or through the executable store, and its results
have the bits of the program compiled for its own horizon."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import h5py
import jax
import numpy as np
import pytest

import ductjax
from ductjax.engine import montecarlo as mc
from ductjax.engine import programs
from ductjax.model import config as C
from ductjax.model.config import to_toml

#: the module names of the engine's programs in JAX's compile log and lowered text
_FORWARD = ("batch_segment", "batch_rollout")


def _study(horizon: float, n: int, seed: int, mass_sd: float, k1: float) -> dict:
    return {
        "study": {"name": "reuse", "n_samples": n, "seed": seed, "trace_samples": 2},
        "time": {"horizon": horizon},
        "uncertainty": {"mass": {"truncated_normal": [1.0, mass_sd, 0.8, 1.2]}},
        "gains": {"k1": k1},
        "requirements": {"pos_max": 0.05},
    }


FIRST = _study(2.0, 16, seed=1, mass_sd=0.05, k1=2.0)
SECOND = _study(3.0, 24, seed=2, mass_sd=0.08, k1=2.5)


def _results(path) -> dict[str, np.ndarray]:
    """ "<controller>/<metric>" -> /metrics/<controller>/<metric>, and "<controller>/e_pos"."""
    with h5py.File(path) as f:
        out = {f"{c}/{k}": v[()] for c, g in f["metrics"].items() for k, v in g.items()}
        return out | {f"{c}/e_pos": g["e_pos"][()] for c, g in f["errors"].items()}


@pytest.fixture(scope="module")
def second_file(tmp_path_factory):
    """The second study's results file, from a process that ran the first study just before;
    and the forward programs that process traced ("first seen") or compiled for it."""
    tmp = tmp_path_factory.mktemp("reuse")
    ductjax.run_study(FIRST, tmp / "first.h5", progress=False)
    traced, compiled = [], []
    first_seen, compile_ = programs._compile_first, jax.stages.Lowered.compile

    def seeing(prog, jitted, tag, *args):
        traced.append(tag)
        return first_seen(prog, jitted, tag, *args)

    def compiling(self, *args, **kwargs):
        head = self.as_text()[:300]
        compiled.extend(name for name in _FORWARD if f"jit_{name}" in head)
        return compile_(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(programs, "_compile_first", seeing)
        mp.setattr(jax.stages.Lowered, "compile", compiling)
        out = ductjax.run_study(SECOND, tmp / "second.h5", progress=False)
    return out, traced, compiled


def test_a_second_study_compiles_no_forward_program(second_file):
    _, traced, compiled = second_file
    assert [t for t in traced if t in ("forward", "rollout")] == [], traced
    assert compiled == []


def test_its_results_have_the_bits_of_the_program_compiled_for_its_horizon(second_file):
    """Against the engine's horizon-static program (``montecarlo.batch_rollout``, the one
    every study ran before), on the same draws and keys."""
    got = _results(second_file[0])
    cfg = C.load_study(SECOND)
    engine = mc.prepare(cfg)
    idx = np.arange(cfg.study.n_samples)
    keys, draws = mc._study_draws(engine, idx)
    plants = mc.plant_batch(engine, draws, len(idx))
    for c in engine.controllers:
        met, e_pos = mc._batch_jit(
            plants,
            mc.controller_params(engine, c),
            engine.path,
            keys,
            engine.sensor,
            controller=c,
            grid=engine.grid,
            observe=mc.e_pos_only,
        )
        e_pos = np.asarray(e_pos)
        assert e_pos.shape == (24, engine.grid.n_kept) == got[f"{c.name}/e_pos"].shape
        assert e_pos.tobytes() == got[f"{c.name}/e_pos"].tobytes(), c.name
        for k, v in mc.defined_metrics(met).items():
            g = got[f"{c.name}/{k}"]
            assert g.dtype == v.dtype and g.tobytes() == v.tobytes(), (c.name, k)


_COMPILED = re.compile(r"Finished XLA compilation of jit\((\w+)\)")
_TRACED = re.compile(r"Finished tracing(?: \+ transforming)? (\w+) for")


def _forward_entries(cache) -> set[str]:
    return {
        p.name
        for p in cache.glob("ductjax-*.bin")
        if p.name.split("-")[1] in ("forward", "rollout")
    }


def test_the_executable_store_serves_another_horizon_and_sample_count(
    tmp_path, second_file, assert_bitwise_equal
):
    """``ductjax run`` of the first study, then of the second in a new process on the same
    cache folder: the second compiles no forward program (JAX's compile log) and adds none to
    the store, nor traces one (found by the key computed without tracing), and its file has
    the bits of the one run after the first in one process."""
    cache = tmp_path / "cache"
    env = os.environ | {"DUCTJAX_CACHE_DIR": str(cache), "JAX_LOG_COMPILES": "1"}
    logs, entries = {}, {}
    for name, study in (("first", FIRST), ("second", SECOND)):
        path = tmp_path / f"{name}.toml"
        path.write_text(to_toml(C.load_study(study)))
        argv = ["run", str(path), "--out", str(tmp_path / f"{name}.h5"), "-q", "--no-report"]
        r = subprocess.run(
            [sys.executable, "-m", "ductjax", *argv], env=env, capture_output=True, text=True
        )
        assert r.returncode == 0, r.stderr[-2000:]
        logs[name], entries[name] = r.stderr, _forward_entries(cache)
    assert {"batch_segment"} <= set(_COMPILED.findall(logs["first"]))  # not vacuous
    assert entries["first"]
    assert not set(_COMPILED.findall(logs["second"])) & set(_FORWARD)
    assert "batch_segment" in _TRACED.findall(logs["first"])  # not vacuous
    assert not set(_TRACED.findall(logs["second"])) & set(_FORWARD)
    assert entries["second"] == entries["first"]
    assert_bitwise_equal(tmp_path / "second.h5", second_file[0])
