"""The executable store's key computed without tracing (ductjax.engine.program_keys): the same
in every process for the same program, and another key, or none, for anything that could
make the program another one."""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from ductjax.engine import montecarlo as mc
from ductjax.engine import programs
from ductjax.engine.program_keys import key_without_tracing
from ductjax.model import metrics as M
from ductjax.model import rollout
from ductjax.model.config import load_study
from ductjax.model.controllers.base import Controller

STUDY = {"study": {"n_samples": 8}, "time": {"horizon": 0.5, "control_dt": 0.02, "substeps": 2}}


class _Caught(Exception):
    pass


def _requests(study: dict = STUDY) -> list[tuple]:
    """The forward programs of a study's first engine call, one per controller (jitted, tag,
    args, static), caught before anything is traced."""
    caught = []

    def catch(requests, *_):
        caught.extend(requests)
        raise _Caught  # out of the engine call, before it runs anything

    engine = mc.prepare(load_study(study))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(programs, "compile_ahead", catch)
        with pytest.raises(_Caught):
            mc.run_chunk(engine, engine.controllers, np.arange(8))
    return caught


def _key(request: tuple) -> str | None:
    f, tag, args, static = request
    return key_without_tracing(f, tag, args, static=static)


_IN_A_CHILD = """
import sys, jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, sys.argv[1])
import test_program_keys as t
print(t._key(t._requests()[0]))
"""


def test_every_process_gives_the_same_key():
    """Not vacuous: the key exists, and two processes with other hash seeds (which reorder
    sets and dicts of strings) compute it alike."""
    here = os.path.dirname(__file__)
    keys = []
    for seed in ("1", "2"):
        r = subprocess.run(
            [sys.executable, "-c", _IN_A_CHILD, here],
            env=os.environ | {"PYTHONHASHSEED": seed, "JAX_PLATFORMS": "cpu"},
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        keys.append(r.stdout.split()[-1])
    assert keys[0] == keys[1] != "None"


def test_another_static_argument_or_shape_is_another_key():
    (f, tag, args, static), *_ = _requests()
    base = key_without_tracing(f, tag, args, static=static)
    assert base is not None
    assert key_without_tracing(f, tag, args, static=static | {"dt": static["dt"] * 2}) != base
    assert key_without_tracing(f, "other", args, static=static) != base
    longer = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct((2 * x.shape[0], *x.shape[1:]), x.dtype) if x.ndim else x,
        args,
    )
    assert key_without_tracing(f, tag, longer, static=static) != base
    # the other controller: another program
    assert len({_key(r) for r in _requests()}) == 2


def test_a_users_function_in_the_program_gives_no_key():
    """A controller whose functions are a user's (here, this test module's): its code is not
    in the key, so the program is traced, never taken from the store by this key."""
    f, tag, args, static = _requests()[0]
    c = static["controller"]
    mine = Controller(name="mine", label="mine", init=c.init, step=lambda *a: c.step(*a), gains={})
    assert key_without_tracing(f, tag, args, static=static | {"controller": mine}) is None
    clone = dataclasses.replace(c)  # ductjax's own functions: keyed
    assert key_without_tracing(f, tag, args, static=static | {"controller": clone}) is not None


def test_a_patched_or_rebound_module_global_is_seen(monkeypatch):
    request = _requests()[0]
    base = _key(request)
    with monkeypatch.context() as mp:  # a function patched in from outside ductjax
        mp.setattr(rollout, "segment_blocks", lambda trace_every: 1)
        assert _key(request) is None
    with monkeypatch.context() as mp:  # a constant rebound
        mp.setattr(rollout, "SEGMENT_STEPS", rollout.SEGMENT_STEPS // 2)
        assert _key(request) not in (None, base)
    with monkeypatch.context() as mp:  # the metrics in another order: ductjax's own objects
        mp.setattr(M, "METRICS", M.METRICS[::-1])
        assert _key(request) not in (None, base)
    extra = M.Metric("x", "m", "a test's", update=lambda s, x: s, finish=lambda s, w: s)
    with monkeypatch.context() as mp:  # a metric declared by a user's code
        mp.setattr(M, "METRICS", (*M.METRICS, extra))
        assert _key(request) is None
    assert _key(request) == base  # all undone


def test_jax_options_that_change_programs_change_the_key():
    request = _requests()[0]
    base = _key(request)
    old = jax.config.jax_numpy_rank_promotion
    try:
        jax.config.update("jax_numpy_rank_promotion", "warn" if old != "warn" else "allow")
        assert _key(request) != base
    finally:
        jax.config.update("jax_numpy_rank_promotion", old)
    logging = jax.config.jax_log_compiles
    try:
        jax.config.update("jax_log_compiles", not logging)  # what is logged: the same program
        assert _key(request) == base
    finally:
        jax.config.update("jax_log_compiles", logging)


def _scaled(x):
    return x * 1.001


def test_patches_that_reach_the_trace_another_way_give_no_key(monkeypatch):
    """Code of a user's that a trace would run, put where ductjax's code finds it: a method
    on a ductjax class, a JAX function, a partial or a namespace holding a user's function
    (each made a stale warm run before the key saw it)."""
    import functools
    import types

    import jax.numpy as jnp

    from ductjax.model import distributions as D
    from ductjax.model import plant

    request = _requests()[0]
    base = _key(request)
    patches = [
        (D.Uniform, "from_unit", lambda self, u: u),
        (jnp, "tanh", lambda x: x),
        (plant, "smooth_sign", functools.partial(_scaled)),
        (plant, "helpers", types.SimpleNamespace(f=_scaled)),
    ]
    for owner, name, value in patches:
        with monkeypatch.context() as mp:
            mp.setattr(owner, name, value, raising=False)
            assert _key(request) is None, name
    with monkeypatch.context() as mp:  # a ductjax function's defaults changed in place
        mp.setattr(rollout.segment_blocks, "__defaults__", (3,))
        assert _key(request) not in (None, base)
    assert _key(request) == base


def test_a_derivative_rule_set_by_a_users_code_gives_no_key(monkeypatch):
    """``trig.sincos`` is a ``jax.custom_jvp``: its rule is part of every gradient program,
    so a rule of a user's (``defjvp``) leaves the program without a key (it made a stale
    ``sensitivity`` before the key read it)."""
    from ductjax.model import trig

    request = _requests()[0]
    assert _key(request) is not None
    monkeypatch.setattr(trig.sincos, "jvp", lambda primals, tangents: (primals, tangents))
    assert _key(request) is None


def test_a_parsed_formula_keeps_the_keys():
    """A process that has parsed an STL formula (the parser object a library's) still has
    keys for its programs."""
    from ductjax.model import stl

    stl._parser()  # the lark parser, kept by the module once built
    assert _key(_requests()[0]) is not None


def test_the_timers_of_studies_fixed_costs_keep_the_keys(monkeypatch):
    """``studies/fixed_costs.py`` times the pieces of a run by putting its timers in place of
    ductjax functions; its timer is described as the function it wraps, so the programs keep
    their key (a warm run traces nothing, as a plain one), and a closure would leave none."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / "fixed_costs.py"
    spec = importlib.util.spec_from_file_location("fixed_costs", path)
    fixed_costs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fixed_costs)
    request = _requests()[0]
    real = programs.compile_ahead
    monkeypatch.setattr(programs, "compile_ahead", fixed_costs._Timed("c", real, {}))
    assert _key(request) is not None
    monkeypatch.setattr(programs, "compile_ahead", lambda *a, **k: real(*a, **k))
    assert _key(request) is None
