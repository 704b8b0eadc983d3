"""Checks of a user's controller before anything runs (docs/model.md, "Controllers").

:func:`check_signature` traces ``init`` and one ``step`` abstractly (``jax.eval_shape``: no
compilation, no computation; a few milliseconds) and says in one line what is wrong with
what they return, where the rollout would otherwise fail deep inside ``lax.scan`` or, worse,
run: a torque of shape [3] loses its third element and one of shape [1] is read as
tau_R = tau_L (an out-of-range index is clamped under ``jit``).

:func:`source_digests` hashes the source of the ``"module:attribute"`` controllers' modules
and of the modules they use from the study's folder, so that a partial study does not resume
with other controller code than the one that ran its first chunks.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import os
import sys
import types
from pathlib import Path
from typing import Any

from ductjax.base.lazyjax import jax, jnp
from ductjax.model.controllers.base import Controller
from ductjax.model.params import ControllerParams
from ductjax.model.plant import PlantState
from ductjax.model.reference import RefSample

__all__ = ["ControllerSignatureError", "check_signature", "source_digests"]

_STEP = "step must return (torque of shape (2,), cstate, info)"


class ControllerSignatureError(TypeError):
    """A controller whose ``init`` or ``step`` does not return what the rollout needs; the
    message is one line that names the controller."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _aval(x: Any) -> str:
    """``float64[2]``, the way JAX writes an abstract array."""
    return f"{jnp.dtype(x.dtype).name}{list(x.shape)}".replace(" ", "")


def _what(x: Any) -> str:
    if isinstance(x, jax.ShapeDtypeStruct):
        return f"an array {_aval(x)}"
    if isinstance(x, (tuple, list)):
        return f"a {type(x).__name__} of {len(x)} values"
    return f"a {type(x).__name__}"


def _same_leaf(a: jax.ShapeDtypeStruct, b: jax.ShapeDtypeStruct) -> bool:
    """Whether ``lax.scan`` takes a carry leaf ``a`` (init) back as ``b`` (step): the same
    shape and dtype, or a weakly typed ``a`` (a Python number) that promotes to ``b``'s."""
    if a.shape != b.shape:
        return False
    if a.dtype == b.dtype:
        return True
    # result_type ignores a ShapeDtypeStruct's weak_type: promote a Python number of its kind
    weak = bool(getattr(a, "weak_type", False))
    return weak and jnp.result_type(jnp.dtype(a.dtype).type(0).item(), b.dtype) == b.dtype


def _check_cstate(who: str, init: Any, out: Any) -> None:
    t_in, t_out = jax.tree_util.tree_structure(init), jax.tree_util.tree_structure(out)
    want = "step must return the cstate it is given (init's pytree structure, shapes, dtypes)"
    if t_in != t_out:
        raise ControllerSignatureError(f"{who}: {want}; init gives {t_in}, step {t_out}")
    for (path, a), b in zip(
        jax.tree_util.tree_flatten_with_path(init)[0], jax.tree_util.tree_leaves(out)
    ):
        if not _same_leaf(a, b):
            where = jax.tree_util.keystr(path) or "the cstate"
            raise ControllerSignatureError(
                f"{who}: {want}; {where} is {_aval(a)} from init, {_aval(b)} from step"
            )


def check_signature(controller: Controller, params: ControllerParams, entry: str = "") -> None:
    """Check that ``init(params)`` and ``step(cstate, obs, ref, params)`` return what the
    rollout needs: a torque [2] of real numbers, a cstate of init's structure, shapes and
    dtypes, and a ``ControlInfo`` of scalars, for scalar ``obs`` and ``ref`` fields in the
    dtype of ``params.dt`` (the study dtype). Traced abstractly: nothing is compiled or run.

    Args:
        controller: the controller.
        params: its parameters as the study gives them (``montecarlo.controller_params``).
        entry: its ``[study] controllers`` entry, to name it (default: its name).

    Raises:
        ControllerSignatureError: one line naming the controller and what was expected.
    """
    who = f"controller {entry or controller.name}"
    try:
        cstate = jax.eval_shape(controller.init, params)
    except Exception as exc:  # the user's code: say what it raised, on one line
        raise ControllerSignatureError(f"{who}: init(params) raised {_first_line(exc)}") from None
    scalar = jax.ShapeDtypeStruct((), jnp.result_type(params.dt))
    obs = PlantState(*[scalar] * len(PlantState._fields))
    ref = RefSample(*[scalar] * len(RefSample._fields))
    try:
        out = jax.eval_shape(controller.step, cstate, obs, ref, params)
    except Exception as exc:
        raise ControllerSignatureError(
            f"{who}: step(cstate, obs, ref, params) raised {_first_line(exc)}"
        ) from None
    if not isinstance(out, (tuple, list)) or len(out) != 3:
        raise ControllerSignatureError(f"{who}: {_STEP}; got {_what(out)}")
    tau, new_cstate, info = out
    if not isinstance(tau, jax.ShapeDtypeStruct):
        raise ControllerSignatureError(f"{who}: {_STEP}; got a torque that is {_what(tau)}")
    if tau.shape != (2,):
        raise ControllerSignatureError(f"{who}: {_STEP}; got a torque of shape {tau.shape}")
    kind = jnp.dtype(tau.dtype).kind
    if kind not in "fiu":  # bool or complex: no torque
        raise ControllerSignatureError(f"{who}: {_STEP}; got a torque of dtype {tau.dtype}")
    fields = [getattr(info, f, None) for f in ("vc1", "vc2")]
    if not all(isinstance(x, jax.ShapeDtypeStruct) and x.shape == () for x in fields):
        raise ControllerSignatureError(
            f"{who}: step must return an info ControlInfo(vc1, vc2) of scalars; got {_what(info)}"
            + "".join(f", {f} {_aval(x)}" for f, x in zip(("vc1", "vc2"), fields) if x is not None)
        )
    _check_cstate(who, cstate, new_cstate)


def _under(module: types.ModuleType | None, root: Path | None) -> bool:
    """Whether an imported module's file lies in ``root`` (the study's controller folder);
    the package's own modules never count (they are the code of every study)."""
    if module is None or root is None:
        return False
    name = module.__name__
    if name == "ductjax" or name.startswith("ductjax."):
        return False
    file = getattr(module, "__file__", None)
    return file is not None and Path(file).resolve().is_relative_to(root)


def _imports(module: types.ModuleType, source: bytes) -> set[str]:
    """The modules that ``module``'s source imports (``import m``, ``from m import x``, ``from
    . import x``; x too, which may be a submodule), read from its syntax tree, so that a
    constant taken by ``from m import C`` counts as well as a function."""
    out = set()
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):  # not Python source (an extension module): no imports
        return out
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                try:
                    base = importlib.util.resolve_name("." * node.level + base, module.__package__)
                except (ImportError, ValueError):
                    continue
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    # ``import a.b`` runs a/__init__.py too
    return {".".join(n.split(".")[:k]) for n in out for k in range(1, n.count(".") + 2)}


def source_digests(modules: list[str], folder: str | os.PathLike | None) -> dict[str, str]:
    """The source hash (16 hex digits) of each of the imported ``modules`` and of every module
    from ``folder`` that they use, transitively, by module name in sorted order.

    Args:
        modules: the modules of the study's ``"module:attribute"`` controllers, imported.
        folder: the study's controller folder (``[study] controller_path``).
    """
    root = Path(folder).resolve() if folder else None
    out: dict[str, str] = {}
    todo = list(modules)
    while todo:
        name = todo.pop()
        mod = sys.modules.get(name)
        if name in out or mod is None:
            continue
        file = getattr(mod, "__file__", None)
        source = Path(file).read_bytes() if file else b""
        out[name] = hashlib.sha256(source).hexdigest()[:16]
        todo += [m for m in _imports(mod, source) if _under(sys.modules.get(m), root)]
    return dict(sorted(out.items()))
