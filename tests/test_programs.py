"""The program store: one compile per program, its machine code loaded onto every device."""

import uuid

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.engine import programs


def _fresh_function():
    # A new function object, and a program no cache holds (another test may have turned the
    # executable store and JAX's persistent cache on in this process): the constant makes the
    # lowered text, which keys both, new.
    salt = float(uuid.uuid4().int % 10**9) * 1e-12

    @jax.jit
    def f(x, y):
        return jnp.sin(x) * y + jnp.cumsum(x) + salt, jnp.sum(x * y)

    return f


@pytest.fixture
def compiles(monkeypatch):
    """Counts XLA compiles made through ``Lowered.compile``."""
    count = [0]
    real = jax.stages.Lowered.compile

    def counting(self, *a, **k):
        count[0] += 1
        return real(self, *a, **k)

    monkeypatch.setattr(jax.stages.Lowered, "compile", counting)
    return count


def _args():
    x = np.linspace(-3.0, 3.0, 37)
    return (x, np.cos(x) + 2.0)


def test_one_compile_serves_every_device_with_the_same_bits(compiles):
    devices = jax.local_devices()
    assert len(devices) > 1, "needs several CPU devices"
    f = _fresh_function()
    exes = [programs.executable(f, "test", _args(), static={}, device=d) for d in devices]
    assert compiles[0] == 1
    expected = jax.tree_util.tree_map(np.asarray, f(*_args()))  # jit's own compile, not counted
    for d, exe in zip(devices, exes):
        out = exe(*jax.device_put(_args(), d))
        assert all(o.devices() == {d} for o in out)
        for a, b in zip(out, expected):
            assert np.array_equal(np.asarray(a), b)
    # asked again, each device gets the executable it has
    assert programs.executable(f, "test", _args(), static={}, device=devices[1]) is exes[1]
    assert compiles[0] == 1


def test_a_program_that_cannot_be_loaded_is_compiled_per_device(compiles, monkeypatch):
    devices = jax.local_devices()[:2]
    assert len(devices) == 2, "needs several CPU devices"

    def broken(*_a, **_k):
        raise RuntimeError("deserialisation failed")

    monkeypatch.setattr(programs, "_load_for", broken)
    f = _fresh_function()
    exes = [programs.executable(f, "test", _args(), static={}, device=d) for d in devices]
    assert compiles[0] == 2
    expected = np.asarray(f(*_args())[0])
    for d, exe in zip(devices, exes):
        assert np.array_equal(np.asarray(exe(*jax.device_put(_args(), d))[0]), expected)


def test_another_shape_is_another_program(compiles):
    f = _fresh_function()
    d = jax.local_devices()[0]
    programs.executable(f, "test", _args(), static={}, device=d)
    x = np.arange(5.0)
    exe = programs.executable(f, "test", (x, x), static={}, device=d)
    assert compiles[0] == 2
    assert np.array_equal(np.asarray(exe(x, x)[1]), np.sum(x * x))


def test_compile_ahead_compiles_each_distinct_program_once(compiles):
    f, g = _fresh_function(), _fresh_function()
    x = np.arange(6.0)
    programs.compile_ahead([(f, "test", _args(), {}), (g, "test", (x, x), {})])
    assert compiles[0] == 2
    for dev in jax.local_devices():
        programs.executable(f, "test", _args(), static={}, device=dev)
        programs.executable(g, "test", (x, x), static={}, device=dev)
    assert compiles[0] == 2


def test_compile_ahead_traces_here_and_loads_only_where_asked(compiles, monkeypatch):
    """Tracing runs in the calling thread (threads would only wait for the GIL), and with
    ``on`` each program is loaded onto its own devices and no other: a study's controllers
    whose pieces run on different devices load one program each."""
    import threading

    devices = jax.local_devices()[:2]
    assert len(devices) == 2, "needs several CPU devices"
    lowered_in, loaded_on = [], []
    lower, load = programs._lower_first, programs._load_for

    def lowering(*a):
        lowered_in.append(threading.current_thread())
        return lower(*a)

    def loading(data, in_tree, out_tree, device):
        loaded_on.append(device)
        return load(data, in_tree, out_tree, device)

    monkeypatch.setattr(programs, "_lower_first", lowering)
    monkeypatch.setattr(programs, "_load_for", loading)
    f, g = _fresh_function(), _fresh_function()
    x = np.arange(6.0)
    programs.compile_ahead(
        [(f, "test", _args(), {}), (g, "test", (x, x), {})], [[devices[0]], devices]
    )
    assert lowered_in == [threading.current_thread()] * 2
    assert compiles[0] == 2
    # f compiled on device 0 only; g compiled on device 0 and loaded onto device 1
    assert loaded_on == [devices[1]]
    assert set(programs._program(programs._signature(f, _args(), {})).per_device) == {devices[0].id}
    for d in devices:
        exe = programs.executable(g, "test", (x, x), static={}, device=d)
        assert np.array_equal(np.asarray(exe(*jax.device_put((x, x), d))[1]), np.sum(x * x))
