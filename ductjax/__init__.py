"""ductjax: Monte Carlo robustness studies of trajectory-tracking control for a skid-steered
duct-cleaning robot, in JAX.

Importing it changes no JAX configuration. Its computations need float64, so a script or
notebook calls ``ductjax.configure()`` first (x64 on, one CPU device per core; the command
line does it itself), or gets a :class:`PrecisionError` (docs/model.md §5).

Public API::

    ductjax.configure()                                     # before any JAX operation
    config = ductjax.load_study("studies/paper_mc.toml")   # or a dict
    path = ductjax.run_study(config, out="results/x/x.h5")
    res = ductjax.open_results(path)                        # numpy arrays + the config

The names are imported on first use (a module ``__getattr__``), so that ``import ductjax``,
and the command line's ``--help``, ``info`` and ``verify``, start without importing JAX.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module that defines it
_LAZY: dict[str, str] = {
    "StudyConfig": "ductjax.config",
    "StudyError": "ductjax.config",
    "load_study": "ductjax.config",
    "CONTROLLERS": "ductjax.controllers",
    "ControlInfo": "ductjax.controllers",
    "Controller": "ductjax.controllers",
    "PrecisionError": "ductjax.jaxsetup",
    "configure": "ductjax.jaxsetup",
    "require_x64": "ductjax.jaxsetup",
    "METRIC_NAMES": "ductjax.metrics",
    "Metrics": "ductjax.metrics",
    "ControllerParams": "ductjax.params",
    "Gains": "ductjax.params",
    "GainSet": "ductjax.params",
    "PlantParams": "ductjax.params",
    "SensorParams": "ductjax.params",
    "TimeGrid": "ductjax.params",
    "PlantState": "ductjax.plant",
    "PATHS": "ductjax.reference",
    "RefSample": "ductjax.reference",
    "SIGNAL_NAMES": "ductjax.rollout",
    "Signals": "ductjax.rollout",
    "rollout": "ductjax.rollout",
    "Results": "ductjax.store",
    "ResultsError": "ductjax.store",
    "open_results": "ductjax.store",
    "run_study": "ductjax.study",
    "simulate": "ductjax.study",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ductjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


class _Package(types.ModuleType):
    """``ductjax.rollout`` is the function, as the eager import made it, although importing
    the submodule ``ductjax.rollout`` sets the package's attribute to the module: a data
    descriptor of the module's class wins over its ``__dict__``."""

    @property
    def rollout(self) -> Any:
        return importlib.import_module("ductjax.rollout").rollout

    @rollout.setter
    def rollout(self, value: Any) -> None:  # the import system binding the submodule
        pass


sys.modules[__name__].__class__ = _Package


if TYPE_CHECKING:  # for type checkers and editors: the same names, eagerly
    from ductjax.config import StudyConfig, StudyError, load_study  # noqa: F401
    from ductjax.controllers import CONTROLLERS, ControlInfo, Controller  # noqa: F401
    from ductjax.jaxsetup import PrecisionError, configure, require_x64  # noqa: F401
    from ductjax.metrics import METRIC_NAMES, Metrics  # noqa: F401
    from ductjax.params import (  # noqa: F401
        ControllerParams,
        Gains,
        GainSet,
        PlantParams,
        SensorParams,
        TimeGrid,
    )
    from ductjax.plant import PlantState  # noqa: F401
    from ductjax.reference import PATHS, RefSample  # noqa: F401
    from ductjax.rollout import SIGNAL_NAMES, Signals, rollout  # noqa: F401
    from ductjax.store import Results, ResultsError, open_results  # noqa: F401
    from ductjax.study import run_study, simulate  # noqa: F401
