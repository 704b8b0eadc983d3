"""A program's key in the executable store, computed without tracing it (docs/performance.md,
"The executable store keyed without tracing").

The store's own key is the program's lowered text, which a warm process must trace and lower
to compute (about 1.4 s per forward program on this project's machine). This key describes
instead what the trace is a function of, and :mod:`ductjax.engine.programs` keeps, under it,
a pointer to the text-keyed entry. It covers:

- the source of every module of the ``ductjax`` package, the versions of Python, JAX,
  jaxlib, NumPy and ml_dtypes, JAX's configuration, the XLA flags, the platform and the CPU
  (:func:`ductjax.base.cache.key_of`);
- the function, its static arguments and its arguments' tree and shapes;
- the state of every loaded ``ductjax`` module: each module-level name and what it is bound
  to, so that a value rebound at run time (a registry extended, a function patched) is seen.

Where any of these cannot be described by content, from ductjax's own code and well-known
libraries alone (a function of a user's module among the static arguments, such as a
controller loaded from ``controller_path``, or patched into a ductjax module), there is no
key: the program is traced, and keyed by its text, as before.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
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


def _library_dirs() -> tuple[str, ...]:
    paths = sysconfig.get_paths()
    return tuple({str(Path(paths[k]).resolve()) for k in ("stdlib", "platstdlib", "purelib")})


@functools.cache
def _is_library(module: str) -> bool:
    """Whether ``module`` is Python's or an installed package's (not ductjax's, not a user's)."""
    top = module.split(".")[0]
    if top in sys.builtin_module_names or top in ("builtins", "jaxlib", "jax"):
        return True
    mod = sys.modules.get(top)
    file = getattr(mod, "__file__", None)
    if not file:
        return False
    return top != "ductjax" and str(Path(file).resolve()).startswith(_library_dirs())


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
    if hasattr(v, "__wrapped__") and callable(v) and not isinstance(v, types.FunctionType):
        return f"wrapped:{d(v.__wrapped__)}"  # jax.jit, functools.wraps
    if isinstance(v, (types.FunctionType, types.BuiltinFunctionType, types.MethodType)):
        if static and getattr(v, "__closure__", None):
            raise _Opaque(f"{v!r} closes over values")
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
    return f"object:{_name(type(v), static=False, kind='type')}"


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


@functools.cache
def _source_digest() -> str:
    """The sha256 of every ``.py`` file of the ductjax package, by relative path."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def _versions() -> str:
    import jaxlib
    import ml_dtypes

    return f"{sys.version}|{jax.__version__}|{jaxlib.__version__}|{np.__version__}|" + str(
        ml_dtypes.__version__
    )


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
            else:
                parts.append(f"{name}.{k}={_describe(v, static=False)}")
    return "\n".join(parts)


def _arguments(args: tuple) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(args)
    text = str(treedef)
    if "0x" in text:  # an object's default repr in the tree's static data: no content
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
    return cache.key_of(*parts)
