"""Controllers: the built-ins by name, and :func:`resolve` for a study's ``[study] controllers``
entry, which is a built-in name or ``"module:attribute"`` naming a :class:`Controller` in a
module outside the package (docs/model.md, "Controllers"). The rollout needs no change for a
new controller."""

from __future__ import annotations

import importlib
import os
import sys

from ductjax.model.controllers.backstepping import backstepping
from ductjax.model.controllers.backstepping_ipd import backstepping_ipd
from ductjax.model.controllers.base import ControlInfo, Controller
from ductjax.model.controllers.checks import (
    ControllerSignatureError,
    check_signature,
    source_digests,
)

CONTROLLERS: dict[str, Controller] = {c.name: c for c in (backstepping, backstepping_ipd)}

__all__ = [
    "CONTROLLERS",
    "Controller",
    "ControlInfo",
    "ControllerNotFound",
    "ControllerSignatureError",
    "backstepping",
    "backstepping_ipd",
    "check_signature",
    "is_external",
    "resolve",
    "source_digests",
]


class ControllerNotFound(LookupError):
    """An entry that names no controller; the message is one line and names what is missing."""


def is_external(entry: str) -> bool:
    """True for a ``"module:attribute"`` entry."""
    return ":" in entry


def resolve(entry: str, folder: str | os.PathLike | None = None) -> Controller:
    """The controller an entry names.

    Args:
        entry: a built-in name (a key of :data:`CONTROLLERS`) or ``"module:attribute"``.
        folder: put first on ``sys.path`` while ``module`` is imported (the study's folder).

    Raises:
        ControllerNotFound: an unknown built-in, a module that does not import, an attribute
            it lacks, or one that is not a :class:`Controller`.
    """
    if not is_external(entry):
        if entry not in CONTROLLERS:
            raise ControllerNotFound(
                f"unknown controller {entry!r} (built-in: {', '.join(CONTROLLERS)}; "
                f'or "module:attribute")'
            )
        return CONTROLLERS[entry]
    module, _, attr = entry.partition(":")
    if not module or not attr:
        raise ControllerNotFound(f'{entry!r}: expected "module:attribute"')
    where = os.fspath(folder) if folder is not None else None
    added = where is not None and where not in sys.path
    if added:
        sys.path.insert(0, where)
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module.startswith(exc.name):
            raise ControllerNotFound(
                f"{entry!r}: no module {module!r}"
                + (f" in {where} or on sys.path" if where else "")
            ) from None
        raise ControllerNotFound(
            f"{entry!r}: importing {module!r} failed: {_first_line(exc)}"
        ) from None
    except SystemExit as exc:  # the module ended the process on import: not the command's way
        raise ControllerNotFound(
            f"{entry!r}: importing {module!r} failed: it called sys.exit({exc.code!r})"
        ) from None
    except Exception as exc:  # the user's module raised: say so on one line
        raise ControllerNotFound(
            f"{entry!r}: importing {module!r} failed: {type(exc).__name__}: {_first_line(exc)}"
        ) from None
    finally:
        if added:
            sys.path.remove(where)
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ControllerNotFound(f"{entry!r}: module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not isinstance(obj, Controller):
        raise ControllerNotFound(
            f"{entry!r}: {attr} is a {type(obj).__name__}, not a ductjax.Controller"
        )
    return obj


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""
