"""JAX as the model layer imports it: at the first computation, not at import.

A study file is validated, and a results file read and verified, with the model's classes and
registries but without one JAX operation, so the commands that only read files (``info``,
``verify``) import no JAX (docs/performance.md, "Commands that import no JAX"). A model module
therefore writes

    from ductjax.base.lazyjax import jax, jnp

and uses ``jax.lax``, ``jnp.where`` etc. as usual: the first attribute read imports the real
module. ``jax`` and ``jnp`` are :class:`types.ModuleType` objects named like the modules they
stand for, so they read the same as those modules to everything that looks at a module's globals
(the executable store's keys, :mod:`ductjax.engine.program_keys`).

What must happen when JAX is imported, such as registering a class as a pytree, is given to
:func:`when_imported`: it runs at once if JAX is imported already, and otherwise right after
``import jax`` completes, whoever imports it first (a user's ``import jax`` included).
"""

from __future__ import annotations

import importlib
import importlib.abc
import sys
import types
from collections.abc import Callable
from typing import Any

__all__ = [
    "imported",
    "jax",
    "jnp",
    "jsp_special",
    "register_dataclass",
    "register_pytree_node_class",
    "when_imported",
]


class _Lazy(types.ModuleType):
    """A stand-in for the module of its name, which it imports at its first attribute read."""

    def __getattr__(self, attr: str) -> Any:
        return getattr(importlib.import_module(self.__name__), attr)


jax = _Lazy("jax")
jnp = _Lazy("jax.numpy")
jsp_special = _Lazy("jax.scipy.special")

_pending: list[Callable[[], Any]] = []


def imported() -> bool:
    """Whether ``import jax`` has run in this process (or is running); not where
    ``sys.modules["jax"]`` is None, which blocks the import."""
    return sys.modules.get("jax") is not None


def when_imported(action: Callable[[], Any]) -> None:
    """Call ``action()`` now if JAX is imported, else right after ``import jax`` has run."""
    if imported():
        action()
        return
    _pending.append(action)
    if _HOOK not in sys.meta_path:
        sys.meta_path.insert(0, _HOOK)


def register_dataclass(cls: type, data_fields: list[str], meta_fields: list[str]) -> type:
    """``jax.tree_util.register_dataclass(cls, ...)``, when JAX is imported; returns ``cls``."""
    when_imported(
        lambda: jax.tree_util.register_dataclass(
            cls, data_fields=data_fields, meta_fields=meta_fields
        )
    )
    return cls


def register_pytree_node_class(cls: type) -> type:
    """``jax.tree_util.register_pytree_node_class(cls)``, when JAX is imported; returns
    ``cls`` (a class decorator, as JAX's is)."""
    when_imported(lambda: jax.tree_util.register_pytree_node_class(cls))
    return cls


class _AfterJaxImport(importlib.abc.MetaPathFinder):
    """Finds ``jax`` as the other finders do, with its loader made to run the pending actions
    once the module has been executed (inside its import, so nothing can use JAX before them).

    It stays on ``sys.meta_path`` until then: a spec looked up and not used (a library's
    ``importlib.util.find_spec("jax")``, to see whether JAX is installed) is not the import."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != "jax":
            return None
        for finder in sys.meta_path:
            find = None if finder is self else getattr(finder, "find_spec", None)
            spec = find(name, path, target) if find is not None else None
            if spec is not None:
                break
        else:
            return None
        loader = spec.loader
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        execute = loader.exec_module

        def exec_module(module: types.ModuleType) -> None:
            execute(module)
            if self in sys.meta_path:
                sys.meta_path.remove(self)
            _run_pending()

        loader.exec_module = exec_module
        return spec


def _run_pending() -> None:
    """Run every pending action, in order; the first error is raised after all have run."""
    error = None
    while _pending:
        try:
            _pending.pop(0)()
        except Exception as exc:  # noqa: BLE001 - the others still run; raised below
            error = error or exc
    if error is not None:
        raise error


_HOOK = _AfterJaxImport()
