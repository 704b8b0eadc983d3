"""A program's key in the executable store, computed without tracing it (docs/performance.md,
"Kept: the executable store keyed without tracing").

The store's own key is the program's lowered text, which a warm process must trace and lower
to compute (about 1.4 s per forward program on this project's machine). This key describes
instead what the trace is a function of, and :mod:`ductjax.engine.programs` keeps, under it,
a pointer to the text-keyed entry. It covers:

- the source of every module of the ``ductjax`` package, the versions of Python and of the
  :data:`LIBRARIES` loaded, JAX's configuration (less its cache and log options), the XLA
  flags, the platform and the CPU (:func:`ductjax.base.cache.key_of`);
- the function, its static arguments and its arguments' tree and shapes;
- the state of every loaded ``ductjax`` module: each module-level name and what it is bound
  to, so that a value rebound at run time (a registry extended, a function patched) is seen.

It assumes that the installed libraries (:data:`LIBRARIES`) are not modified in the process:
their versions stand for their code (a process that patches JAX should turn the cache off,
``DUCTJAX_CACHE_DIR=none``). Where any of the above cannot be described by content, from
ductjax's own code and those libraries alone (a function of a user's module among the static
arguments, such as a controller loaded from ``controller_path``, or patched into a ductjax
module), there is no key: the program is traced, and keyed by its text, as before.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import re
import sys
import sysconfig
import types
from pathlib import Path
from typing import Any

import jax
import numpy as np

__all__ = ["key_without_tracing"]

#: JAX options that change no program: where the caches are, and what is logged
_NOT_PROGRAM = (
    "jax_compilation_cache_dir",
    "jax_log_compiles",
    "jax_explain_cache_misses",
    "jax_logging_level",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_persistent_cache_min_entry_size_bytes",
    "jax_raise_persistent_cache_errors",
)


class _Opaque(Exception):
    """A value that cannot be described by its content."""


#: The installed packages a traced program may call into, whose versions are in the key; any
#: other package's code is a user's here (its edits are in no version the key holds).
LIBRARIES = ("jax", "jaxlib", "numpy", "ml_dtypes", "scipy", "opt_einsum", "lark")

#: Library modules whose functions ductjax's traces call by attribute (``jnp.tanh``): a user's
#: function put in their place is looked for, as in a ductjax module.
_CALLED = (
    "jax", "jax.numpy", "jax.lax", "jax.random", "jax.nn", "jax.scipy.special", "jax.tree_util",
    "jax.scipy", "numpy", "math", "functools", "operator",
)  # fmt: skip


@functools.cache
def _is_library(module: str) -> bool:
    """Whether ``module`` is Python's own or one of :data:`LIBRARIES` (not ductjax's, not a
    user's, not another installed package's)."""
    top = module.split(".")[0]
    if top in LIBRARIES or top.startswith("namedtuple_"):  # a NamedTuple's generated __new__
        return True
    if top not in sys.stdlib_module_names:
        return False
    file = getattr(sys.modules.get(top), "__file__", None)
    if not file:  # built in, or frozen
        return True
    paths = sysconfig.get_paths()
    where = str(Path(file).resolve())
    stdlib = tuple(str(Path(paths[k]).resolve()) for k in ("stdlib", "platstdlib"))
    installed = tuple(str(Path(paths[k]).resolve()) for k in ("purelib", "platlib"))
    return where.startswith(stdlib) and not where.startswith(installed)


def _ours(module: str | None) -> bool:
    return bool(module) and (module == "ductjax" or module.startswith("ductjax."))


def _describe(v: Any, *, static: bool, depth: int = 0) -> str:
    """A description of ``v`` that two processes give alike exactly when it is the same.

    ``static``: ``v`` is a static argument, which a trace calls into, so a function must be
    ductjax's own (its source is in the key) and a plain, closure-free module-level one.
    Otherwise ``v`` is a module's global, where a library's function or object is described
    by its name and type, and a user's code makes the whole key opaque."""
    if depth > 12:
        raise _Opaque("too deep")
    d = functools.partial(_describe, static=static, depth=depth + 1)
    if v is None or isinstance(v, (bool, int, float, str, bytes, complex)):
        return f"{type(v).__name__}:{v!r}"
    if isinstance(v, (np.dtype, np.generic)):
        return f"np:{v.dtype if isinstance(v, np.generic) else v}:{v!r}"
    if isinstance(v, np.ndarray):
        data = hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
        return f"ndarray:{v.dtype}:{v.shape}:{data}"
    if isinstance(v, types.ModuleType):
        return f"module:{v.__name__}"
    if isinstance(v, type):
        return _name(v, static=static, kind="type")
    if isinstance(v, enum.Enum):
        return f"enum:{_name(type(v), static=static, kind='type')}.{v.name}"
    if isinstance(v, functools.partial):
        return f"partial:{d(v.func)}({','.join(map(d, v.args))};{d(v.keywords)})"
    if isinstance(v, types.MethodType):
        return f"method:{d(v.__func__)}@{d(v.__self__)}"
    if isinstance(v, (staticmethod, classmethod)):
        return f"{type(v).__name__}:{d(v.__func__)}"
    if isinstance(v, property):
        return f"property:{d(v.fget)},{d(v.fset)},{d(v.fdel)}"
    if hasattr(v, "__wrapped__") and callable(v) and not isinstance(v, types.FunctionType):
        # jax.jit, functools.cache, jax.custom_jvp: the function, and what the wrapper holds
        # besides it (a custom_jvp's rule, set by defjvp)
        held = {k: x for k, x in getattr(v, "__dict__", {}).items() if not k.startswith("_")}
        return f"wrapped:{d(v.__wrapped__)}:{d(held)}"
    if isinstance(v, types.FunctionType):
        if static and v.__closure__:
            raise _Opaque(f"{v!r} closes over values")
        name = _name(v, static=static, kind="fn")
        if not _ours(v.__module__):
            return name
        # the code and defaults it has now, which a patch of the function's internals changes
        code = hashlib.sha256(_code(v.__code__).encode()).hexdigest()[:16]
        cells = tuple(c.cell_contents for c in v.__closure__ or ())
        return f"{name}:{code}:{d(v.__defaults__)}:{d(v.__kwdefaults__)}:{d(cells)}"
    if isinstance(v, types.BuiltinFunctionType):
        return _name(v, static=static, kind="fn")
    if dataclasses.is_dataclass(v):
        kind = _name(type(v), static=static, kind="dataclass")
        fields = ",".join(f"{f.name}={d(getattr(v, f.name))}" for f in dataclasses.fields(v))
        return f"{kind}({fields})"
    if isinstance(v, tuple):  # NamedTuples too
        return f"{_name(type(v), static=static, kind='tuple')}({','.join(map(d, v))})"
    if isinstance(v, list):
        return f"list[{','.join(map(d, v))}]"
    if isinstance(v, (frozenset, set)):
        return f"set{{{','.join(sorted(map(d, v)))}}}"
    if isinstance(v, dict) or type(v).__name__ == "mappingproxy":
        items = sorted((d(k), d(x)) for k, x in v.items())
        return "dict{" + ",".join(f"{k}:{x}" for k, x in items) + "}"
    if isinstance(v, jax.Array):
        return d(np.asarray(v))
    if static:
        raise _Opaque(f"{type(v)!r}")
    kind = _name(type(v), static=False, kind="object")  # a user's class: opaque
    if isinstance(v, re.Pattern):
        return f"{kind}:{v.pattern!r}"
    if _ours(type(v).__module__) or isinstance(v, types.SimpleNamespace):
        return f"{kind}{d(vars(v)) if hasattr(v, '__dict__') else ''}"
    return kind  # a library's object: a lock, a typing form, a __future__ feature


def _code(code: types.CodeType) -> str:
    """A code object's bytecode, names and constants, nested code included, in an order that
    does not depend on the hash seed (a frozenset constant's repr does)."""

    def const(c: Any) -> str:
        if isinstance(c, types.CodeType):
            return _code(c)
        if isinstance(c, (frozenset, set)):
            return "{" + ",".join(sorted(map(const, c))) + "}"
        if isinstance(c, tuple):
            return "(" + ",".join(map(const, c)) + ")"
        return repr(c)

    return f"{code.co_code.hex()}|{code.co_names}|{','.join(map(const, code.co_consts))}"


def _name(obj: Any, *, static: bool, kind: str) -> str:
    module = getattr(obj, "__module__", None) or ""
    qualname = getattr(obj, "__qualname__", None) or getattr(obj, "__name__", "")
    if _ours(module):
        if static and "<" in qualname:  # a lambda or a nested function: not one name
            raise _Opaque(f"{module}.{qualname}")
    elif static and kind in ("fn", "dataclass"):  # the trace runs it: its code must be ours
        raise _Opaque(f"{module}.{qualname} is not ductjax's")
    elif not _is_library(module):
        raise _Opaque(f"{module}.{qualname} is neither ductjax's nor a library's")
    return f"{kind}:{module}.{qualname}"


def _class_body(cls: type) -> str:
    """A ductjax class's own attributes and methods, as they are now (a method patched in
    from a user's code makes the key opaque). A private class's data is its run-time state
    (``programs._CacheHits``' counts): described by its type only."""
    skip = ("__dict__", "__weakref__", "__doc__", "__module__", "__annotations__")
    items = sorted((k, v) for k, v in vars(cls).items() if k not in skip)
    private = cls.__name__.startswith("_")

    def describe(v: Any) -> str:
        if private and isinstance(v, (bool, int, float, str, dict, list, set)):
            return type(v).__name__
        return _describe(v, static=False, depth=1)

    return ",".join(f"{k}={describe(v)}" for k, v in items)


def _library_patches() -> None:
    """Raise :class:`_Opaque` if a function of a user's (or another package's) code sits in
    one of the library modules that ductjax's traces call into (:data:`_CALLED`)."""
    for name in _CALLED:
        module = sys.modules.get(name)
        for k, v in vars(module).items() if module is not None else ():
            if isinstance(v, functools.partial):
                v = v.func
            if isinstance(v, (types.FunctionType, types.MethodType)):
                owner = getattr(v, "__module__", None) or ""
                if not (_ours(owner) or _is_library(owner)):
                    raise _Opaque(f"{name}.{k} is {owner}'s")


def _source_digest() -> str:
    """The sha256 of every ``.py`` file of the ductjax package, by relative path: read each
    time (about 10 ms), so that a module reloaded after an edit is another key."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def _versions() -> str:
    """Python's version and those of the :data:`LIBRARIES` this process has imported."""
    loaded = (sys.modules.get(name) for name in LIBRARIES)
    return sys.version + "|" + "|".join(str(getattr(m, "__version__", "")) for m in loaded if m)


def _jax_config() -> str:
    values = {k: v for k, v in jax.config.values.items() if k not in _NOT_PROGRAM}
    return repr(sorted((k, repr(v)) for k, v in values.items()))


def _module_state() -> str:
    """Every loaded ductjax module's globals (a private container by its type only: those
    are caches that fill as the process runs)."""
    parts = []
    for name in sorted(m for m in list(sys.modules) if _ours(m)):
        module = sys.modules.get(name)
        if module is None:
            continue
        for k, v in sorted(vars(module).items()):
            if k.startswith("__"):
                continue
            if k.startswith("_") and isinstance(v, (dict, list, set)):
                parts.append(f"{name}.{k}={type(v).__name__}")
            elif isinstance(v, type) and v.__module__ == name:  # defined here
                parts.append(f"{name}.{k}=class{{{_class_body(v)}}}")
            else:
                parts.append(f"{name}.{k}={_describe(v, static=False)}")
    _library_patches()
    return "\n".join(parts)


def _arguments(args: tuple) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(args)
    text = str(treedef)
    if "0x" in text or "..." in text:  # an object's address, or an array's repr cut short
        raise _Opaque(text)
    shapes = [
        (np.shape(x), str(getattr(x, "dtype", type(x))), bool(getattr(x, "weak_type", False)))
        for x in leaves
    ]
    return f"{text}|{shapes}"


def key_without_tracing(jitted: Any, tag: str, args: tuple, *, static: dict) -> str | None:
    """The key of program ``jitted(*args, **static)`` (see the module's docstring), or None
    where something it depends on cannot be described by its content."""
    from ductjax.base import cache

    try:
        parts = (
            "program-key-1",
            tag,
            _describe(jitted, static=True),
            ",".join(f"{k}={_describe(v, static=True)}" for k, v in sorted(static.items())),
            _arguments(args),
            _source_digest(),
            _versions(),
            _jax_config(),
            _module_state(),
        )
    except _Opaque:
        return None
    except Exception:  # noqa: BLE001 - an object that fails to describe itself: no key
        return None
    return cache.key_of(*parts)
