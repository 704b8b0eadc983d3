"""Compiled programs kept for the process, each compiled once and run on every device.

A ``jax.jit`` function called under ``jax.default_device(d)`` compiles its own copy for each
CPU device d. The engines here instead compile a program once (on the first device that asks
for it) and load its serialised machine code onto every other device, with only the device
assignment replaced: the same code, so the same bits, without compiling again
(docs/performance.md, "One executable per program"). The serialised code is also kept in
the executable store of :mod:`ductjax.base.cache`, keyed by the program's lowered text, so a warm
process compiles nothing.

:func:`executable` is the one entry point (:func:`run` calls it); :func:`compile_ahead`
compiles several distinct programs at once, one thread per device, before a command needs
them.
"""

from __future__ import annotations

import dataclasses
import io
import pickle
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import numpy as np

from ductjax.base.progress import compiling

__all__ = [
    "executable",
    "run",
    "compile_ahead",
    "current_device",
    "output_shapes",
    "PROGRAMS_MAX",
]

#: Programs kept in this process (least recently used dropped first). The gradient commands
#: cycle through a few per controller (forward, reverse, pieces), so well over 16; a dropped
#: one costs a trace and a load from the executable store, or a compile without it.
PROGRAMS_MAX = 64


def _load_for(data: bytes, in_tree: Any, out_tree: Any, device: Any) -> Any:
    """A serialised single-device executable (``jax.experimental.serialize_executable``)
    loaded for ``device``, with its device assignment replaced."""
    from jax._src import compiler
    from jax.experimental import serialize_executable as se

    class _Unpickler(se._JaxPjrtUnpickler):
        def persistent_load(self, pid: Any) -> Any:
            if pid[0] == "device":
                return device
            if pid[0] == "exec":
                opts = compiler.get_compile_options(
                    num_replicas=1, num_partitions=1, device_assignment=[device]
                )
                return self.backend.deserialize_executable(
                    pid[1], executable_devices=self.execution_devices, compile_options=opts
                )
            return super().persistent_load(pid)

    unloaded, args_info, no_kwargs = _Unpickler(io.BytesIO(data), device.client, [device]).load()
    return jax.stages.Compiled(
        unloaded.load(), [], in_tree.unflatten(args_info), out_tree, no_kwargs=no_kwargs
    )


class _CacheHits:
    """Counts JAX persistent-cache hits (``jax.monitoring`` events), from the first compile
    on (registered then, not on import), per thread: JAX reports a hit in the thread that
    compiles, and :func:`compile_ahead` compiles in several at once, so a process-wide count
    would take another thread's hit for this one's (and its program, compiled here, would
    not be kept in the executable store)."""

    listening = False
    _here = threading.local()

    @classmethod
    def listen(cls, event: str, **_: Any) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            cls._here.count = cls.in_this_thread() + 1

    @classmethod
    def in_this_thread(cls) -> int:
        return getattr(cls._here, "count", 0)

    @classmethod
    def start(cls) -> None:
        if not cls.listening:
            jax.monitoring.register_event_listener(cls.listen)
            cls.listening = True


@dataclasses.dataclass
class _Program:
    """One program (a jitted function at one signature): its serialised code, once known,
    and its executable per device id."""

    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    data: bytes | None = None
    trees: tuple[Any, Any] | None = None  # (in_tree, out_tree)
    loadable: bool = True
    per_device: dict[int, Any] = dataclasses.field(default_factory=dict)


_PROGRAMS: dict[Any, _Program] = {}
_PROGRAMS_LOCK = threading.Lock()


def _signature(jitted: Callable, args: tuple, static: dict) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(args)
    return (
        jitted,
        tuple(sorted(static.items(), key=lambda kv: kv[0])),
        treedef,
        tuple(
            (np.shape(x), str(getattr(x, "dtype", type(x))), getattr(x, "weak_type", False))
            for x in leaves
        ),
    )


def _program(sig: tuple) -> _Program:
    with _PROGRAMS_LOCK:
        prog = _PROGRAMS.pop(sig, None) or _Program()
        _PROGRAMS[sig] = prog  # most recently used last
        while len(_PROGRAMS) > PROGRAMS_MAX:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        return prog


def _placed(args: tuple, device: Any) -> tuple:
    """``args`` on ``device``: arrays put there, abstract values (``jax.ShapeDtypeStruct``,
    e.g. from ``eval_shape``) given that device's sharding, so that a program can be
    compiled before its inputs exist; either way the same lowering."""
    sharding = jax.sharding.SingleDeviceSharding(device)

    def place(x: Any) -> Any:
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding, weak_type=x.weak_type)
        return jax.device_put(x, device)

    return jax.tree_util.tree_map(place, args)


def _lower_first(
    prog: _Program, jitted: Any, tag: str, args: tuple, static: dict, device: Any
) -> tuple[Any, str, str | None] | None:
    """Find the program's code in the executable store, or trace and lower it for
    ``device``: sets ``prog.trees``, and ``prog.data`` when the store holds the code.
    Returns (the lowered program, its store name, its pointer's name) when it must still be
    compiled, else None.

    The store is looked up first under the key computed without tracing
    (:mod:`ductjax.engine.program_keys`), whose entry points to the text-keyed one and holds
    the program's argument and result trees; without it, the program is traced."""
    from ductjax.base import cache

    pointer = _pointer(jitted, tag, args, static)
    if pointer is not None and _from_pointer(prog, pointer):
        return None
    _CacheHits.start()
    lowered = jitted.lower(*_placed(args, device), **static)
    prog.trees = (jax.tree_util.tree_flatten(lowered.args_info)[1], lowered.out_tree)
    name = f"ductjax-{tag}-{cache.key_of(lowered.as_text())}.bin"
    data = cache.load_bytes(name)
    if data is None:
        return lowered, name, pointer
    prog.data = data
    _save_pointer(prog, pointer, name)
    return None


def _pointer(jitted: Any, tag: str, args: tuple, static: dict) -> str | None:
    """The store's name for the pointer of the program's key without tracing; None when the
    store is off or the program has no such key (a user's code among what it is a function
    of)."""
    from ductjax.base import cache

    if not cache.active():
        return None
    from ductjax.engine.program_keys import key_without_tracing

    key = key_without_tracing(jitted, tag, args, static=static)
    return None if key is None else f"ductjax-{tag}-untraced-{key}.bin"


def _from_pointer(prog: _Program, pointer: str) -> bool:
    """Whether the store's entry ``pointer`` and the code it points to were found (then
    ``prog.trees`` and ``prog.data`` are set)."""
    from ductjax.base import cache

    payload = cache.load_bytes(pointer)
    if payload is None:
        return False
    try:
        name, in_tree, out_tree = pickle.loads(payload)
    except Exception:  # noqa: BLE001 - unreadable here (a class moved): trace instead
        return False
    data = cache.load_bytes(name)
    if data is None:
        return False
    prog.trees, prog.data = (in_tree, out_tree), data
    return True


def _save_pointer(prog: _Program, pointer: str | None, name: str) -> None:
    from ductjax.base import cache

    if pointer is None or prog.trees is None:
        return
    try:
        cache.save_bytes(pointer, pickle.dumps((name, *prog.trees)))
    except Exception:  # noqa: BLE001 - a tree that does not pickle: no pointer, traced next time
        pass


def _compile_lowered(prog: _Program, lowered: Any, name: str, pointer: str | None = None) -> Any:
    """Compile ``lowered`` and keep its serialised code for the other devices (and in the
    executable store as ``name``, with ``pointer`` to it). XLA's CPU client cannot serialise
    again an executable that JAX's own persistent cache loaded; then, or when the
    serialisation fails in any way (a private JAX API moved), each device compiles its own
    copy."""
    from jax.experimental import serialize_executable as se

    from ductjax.base import cache

    hits = _CacheHits.in_this_thread()
    first = lowered.compile()
    if _CacheHits.in_this_thread() != hits:  # JAX's cache loaded it: not serialisable here
        prog.loadable = False
        return first
    try:
        data = se.serialize(first)[0]
        cache.save_bytes(name, data)
    except Exception:  # noqa: BLE001 - not serialisable here: compile per device
        prog.loadable = False
        return first
    prog.data = data
    _save_pointer(prog, pointer, name)
    return first


def _compile_first(prog: _Program, jitted: Any, tag: str, args: tuple, static: dict, device):
    """Compile the program for ``device``, or find its code in the executable store (then
    None: it is loaded like any other device's)."""
    todo = _lower_first(prog, jitted, tag, args, static, device)
    return None if todo is None else _compile_lowered(prog, *todo)


def executable(jitted: Any, tag: str, args: tuple, *, static: dict, device: Any) -> Any:
    """The compiled ``jitted(*args, **static)`` for ``device`` (a ``jax.stages.Compiled``;
    call it with ``args`` placed on that device). ``args`` may hold abstract values
    (``jax.ShapeDtypeStruct``) in place of arrays, to compile ahead.

    The program is compiled once per process, whichever device asks first, and its machine
    code is loaded onto each other device. ``tag`` names it in the executable store
    (``ductjax-<tag>-<key>.bin``)."""
    prog = _program(_signature(jitted, args, static))
    with prog.lock:
        exe = prog.per_device.get(device.id)
        if exe is not None:
            return exe
        if prog.trees is None:
            exe = _compile_first(prog, jitted, tag, args, static, device)
        if exe is None and prog.loadable and prog.data is not None:
            try:
                exe = _load_for(prog.data, *prog.trees, device)
            except Exception:  # noqa: BLE001 - a private JAX API moved: compile here
                prog.loadable = False
        if exe is None:
            exe = jitted.lower(*_placed(args, device), **static).compile()
        prog.per_device[device.id] = exe
        return exe


def output_shapes(jitted: Any, tag: str, args: tuple, *, static: dict) -> Any | None:
    """The outputs of ``jitted(*args, **static)`` as ``jax.ShapeDtypeStruct`` values, where the
    program is compiled in this process or found in the executable store without tracing
    (then it is loaded onto the current device, as its first call would); else None, and
    nothing is traced or compiled."""
    prog = _program(_signature(jitted, args, static))
    if prog.trees is None:
        pointer = _pointer(jitted, tag, args, static)
        with prog.lock:
            found = prog.trees is not None or (pointer is not None and _from_pointer(prog, pointer))
        if not found:
            return None
    return executable(jitted, tag, args, static=static, device=current_device()).out_info


def current_device() -> Any:
    """The device ``jax.default_device`` names in this thread, else the first local one."""
    device = jax.config.jax_default_device or jax.local_devices()[0]
    if isinstance(device, str):  # a platform name: its first device
        device = jax.local_devices(backend=device)[0]
    return device


def run(jitted: Any, tag: str, args: tuple, *, static: dict, device: Any) -> Any:
    """``jitted(*args, **static)`` computed on ``device`` by its :func:`executable`."""
    return executable(jitted, tag, args, static=static, device=device)(
        *jax.device_put(args, device)
    )


def compile_ahead(
    requests: Sequence[tuple[Any, str, tuple, dict]], on: Sequence[Sequence] | None = None
) -> None:
    """Compile the distinct programs of ``requests`` [(jitted, tag, args, static)] that this
    process has not compiled yet, at once, so that the calls that follow find them compiled;
    with ``on`` (one list of devices per request), also load request i onto each device of
    ``on[i]``, compiling it on the first.

    The programs are traced and lowered one after the other in this thread (Python, under
    the GIL: threads would only wait for each other), then compiled and loaded with one
    thread per device (XLA compiles a program on one core, and loads it without the GIL)."""
    local = jax.local_devices()
    on = [list(ds) for ds in on] if on is not None else [[]] * len(requests)
    todo: dict[tuple, tuple] = {}
    for i, r in enumerate(requests):
        sig = _signature(r[0], r[2], r[3])
        with _PROGRAMS_LOCK:
            done = sig in _PROGRAMS and _PROGRAMS[sig].trees is not None
        if not done:  # program i on its first device, else on the local devices in turn
            todo.setdefault(sig, (*r, on[i][0] if on[i] else local[len(todo) % len(local)]))
    pending = list(todo.values())
    # device by device, so that the threads load different programs at a time (a program
    # loads under its lock)
    loads = [
        (*r, ds[k])
        for k in range(max(map(len, on), default=0))
        for r, ds in zip(requests, on)
        if k < len(ds)
    ]
    with compiling(len(pending)):  # a phase of the command's progress display, if it has one
        _compile_all(pending)
        _in_threads(lambda job: executable(*job[:3], static=job[3], device=job[4]), loads)


def _compile_all(pending: list[tuple[Any, str, tuple, dict, Any]]) -> None:
    """Compile each of ``pending`` [(jitted, tag, args, static, device)] for its device."""
    lowered = []
    for f, tag, args, static, device in pending:
        prog = _program(_signature(f, args, static))
        with prog.lock:
            if prog.trees is None:
                todo = _lower_first(prog, f, tag, args, static, device)
                if todo is not None:
                    lowered.append((prog, device, *todo))

    def compile_one(job: tuple) -> None:
        prog, device, *todo = job
        with prog.lock:
            prog.per_device.setdefault(device.id, _compile_lowered(prog, *todo))

    _in_threads(compile_one, lowered)


def _in_threads(work: Callable[[Any], None], jobs: list) -> None:
    """``work(job)`` for each of ``jobs``, in up to one thread per local device."""
    n = min(len(jobs), len(jax.local_devices()))
    if n <= 1:
        for job in jobs:
            work(job)
        return
    with ThreadPoolExecutor(max_workers=n) as pool:
        list(pool.map(work, jobs))
