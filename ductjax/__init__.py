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
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module that defines it
_LAZY: dict[str, str] = {
    "StudyConfig": "ductjax.model.config",
    "StudyError": "ductjax.model.config",
    "load_study": "ductjax.model.config",
    "CONTROLLERS": "ductjax.model.controllers",
    "ControlInfo": "ductjax.model.controllers",
    "Controller": "ductjax.model.controllers",
    "PrecisionError": "ductjax.base.jaxsetup",
    "configure": "ductjax.base.jaxsetup",
    "require_x64": "ductjax.base.jaxsetup",
    "METRIC_NAMES": "ductjax.model.metrics",
    "Metrics": "ductjax.model.metrics",
    "ControllerParams": "ductjax.model.params",
    "Gains": "ductjax.model.params",
    "GainSet": "ductjax.model.params",
    "PlantParams": "ductjax.model.params",
    "SensorParams": "ductjax.model.params",
    "TimeGrid": "ductjax.model.params",
    "PlantState": "ductjax.model.plant",
    "PATHS": "ductjax.model.reference",
    "RefSample": "ductjax.model.reference",
    "SIGNAL_NAMES": "ductjax.model.rollout",
    "Signals": "ductjax.model.rollout",
    "rollout": "ductjax.model.rollout",
    "Results": "ductjax.store",
    "ResultsError": "ductjax.store",
    "open_results": "ductjax.store",
    "run_study": "ductjax.analysis.study",
    "simulate": "ductjax.analysis.study",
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


if TYPE_CHECKING:  # for type checkers and editors: the same names, eagerly
    from ductjax.analysis.study import run_study, simulate  # noqa: F401
    from ductjax.base.jaxsetup import PrecisionError, configure, require_x64  # noqa: F401
    from ductjax.model.config import StudyConfig, StudyError, load_study  # noqa: F401
    from ductjax.model.controllers import CONTROLLERS, ControlInfo, Controller  # noqa: F401
    from ductjax.model.metrics import METRIC_NAMES, Metrics  # noqa: F401
    from ductjax.model.params import (  # noqa: F401
        ControllerParams,
        Gains,
        GainSet,
        PlantParams,
        SensorParams,
        TimeGrid,
    )
    from ductjax.model.plant import PlantState  # noqa: F401
    from ductjax.model.reference import PATHS, RefSample  # noqa: F401
    from ductjax.model.rollout import SIGNAL_NAMES, Signals, rollout  # noqa: F401
    from ductjax.store import Results, ResultsError, open_results  # noqa: F401
