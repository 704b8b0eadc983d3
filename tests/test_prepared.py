"""The engine takes the prepared study (``montecarlo.prepare``): the same bits and the same
compiled programs as the ``StudyConfig`` path, and a study is prepared once."""

import collections
import dataclasses
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from ductjax import load_study, run_study
from ductjax.engine import autodiff as ad
from ductjax.engine import montecarlo as mc
from ductjax.engine import programs
from ductjax.model.metrics import METRIC_NAMES
from ductjax.model.params import TimeGrid, cast

CTRL = "backstepping_ipd"


def _fresh(cfg):
    """A preparation of ``cfg`` of its own (not the one ``prepare`` keeps)."""
    return mc._prepare.__wrapped__(cfg)


def test_the_prepared_study_holds_the_configs_pytrees(short_study):
    cfg = load_study(short_study(dtype="float32"))
    engine = mc.prepare(cfg)
    assert mc.prepare(cfg) is engine and mc.prepare(engine) is engine  # prepared once
    assert engine.grid == TimeGrid(
        n_steps=cfg.time.n_steps,
        dt=cfg.time.control_dt,
        substeps=cfg.time.substeps,
        trace_every=cfg.study.trace_every,
    )
    assert engine.dtype == jnp.float32 and engine.sensor is None  # [sensor] all 0: noise off
    assert [c.name for c in engine.controllers] == list(cfg.controller_names)
    for c in cfg.controller_names:
        cp = mc.controller_params(engine, c)
        want = cast(cfg.gains_of(c), jnp.float32)
        assert [float(v) for v in cp.gains.values()] == [float(v) for v in want.values()]
        assert cp.dt.dtype == jnp.float32 and float(cp.dt) == np.float32(cfg.time.control_dt)
        assert float(cp.model.mass) == np.float32(cfg.plant.mass)
    with pytest.raises(dataclasses.FrozenInstanceError):
        engine.grid = None


def test_the_engine_gives_the_config_paths_bits_on_the_same_program(short_study):
    """run_samples, evaluate and the gradient engine's batch take the prepared study and give
    bitwise the metrics of the config path, on the programs the config path compiled."""
    cfg = load_study(short_study() | {"time": {"horizon": 1.0}})
    idx = np.arange(8)
    mc._prepare.cache_clear()
    by_config, e_config = mc.run_samples(cfg, CTRL, idx)
    before = len(programs._PROGRAMS)
    engine = _fresh(cfg)
    assert engine is not mc.prepare(cfg)
    by_engine, e_engine = mc.run_samples(engine, CTRL, idx)
    assert len(programs._PROGRAMS) == before  # no new program: the same signature
    assert np.array_equal(e_config, e_engine)
    for k in METRIC_NAMES:
        assert np.array_equal(by_config[k], by_engine[k], equal_nan=True), k

    a = ad.batch_metrics(
        ad.controller_params(cfg, CTRL), ad.Batch.of(cfg, CTRL, idx[:3], size=8), ("pos_rms",)
    )
    n = len(programs._PROGRAMS)
    b = ad.batch_metrics(
        ad.controller_params(engine, CTRL),
        ad.Batch.of(engine, CTRL, idx[:3], size=8),
        ("pos_rms",),
    )
    assert len(programs._PROGRAMS) == n
    assert np.array_equal(a.values, b.values) and np.array_equal(a.status, b.status)
    # the gradient engine's forward pass and the Monte Carlo engine agree to rounding
    np.testing.assert_allclose(b.values[0], by_engine["pos_rms"][:3], rtol=1e-9)


def test_run_study_prepares_its_config_once(short_study, tmp_path):
    """run_study hands its config to the engine once: no function of montecarlo.py but
    ``prepare`` receives it, the pytrees are built once, and config.py is asked for each
    controller's gains once."""
    cfg = load_study(short_study())
    mc._prepare.cache_clear()
    entered: dict[str, collections.Counter] = {
        "montecarlo.py": collections.Counter(),
        "config.py": collections.Counter(),
    }

    def profile(frame, event, arg):
        if event != "call":
            return
        where = frame.f_code.co_filename.rsplit("/", 1)[-1]
        if where not in entered or "ductjax" not in frame.f_code.co_filename:
            return
        code = frame.f_code
        names = code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]
        if any(frame.f_locals.get(a) is cfg for a in names):
            entered[where][code.co_name] += 1

    sys.setprofile(profile)
    try:
        run_study(cfg, out=tmp_path / "s.h5", progress=False)
    finally:
        sys.setprofile(None)
    assert set(entered["montecarlo.py"]) == {"prepare", "_prepare"}, entered
    assert entered["montecarlo.py"]["_prepare"] == 1
    assert entered["config.py"]["gains_of"] == len(cfg.controller_names), entered


def test_the_engines_options_are_keyword_only():
    """Past the data a public engine function computes with, its options are keyword-only;
    the worst-case search and the margin take at most the study, controller and metric
    positionally."""
    import inspect

    from ductjax.analysis import worstcase as W
    from ductjax.model.rollout import rollout

    def positional(f):
        kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
        return [p for p in inspect.signature(f).parameters.values() if p.kind in kinds]

    for f in (
        rollout,
        mc.evaluate,
        mc.run_samples,
        mc.run_traces,
        mc.run_nominal,
        mc.run_chunk,
        ad.Batch.of,
        ad.Batch.of_draws,
        ad.batch_metrics,
    ):
        with_default = [p.name for p in positional(f) if p.default is not p.empty]
        assert not with_default, (f.__qualname__, with_default)
    for f in (W.search, W.worst_case, W.margin):
        assert [p.name for p in positional(f)] == ["config", "controller", "metric"], f
