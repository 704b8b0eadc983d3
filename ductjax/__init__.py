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
"""

__version__ = "0.1.0"

from ductjax.config import StudyConfig, StudyError, load_study  # noqa: E402
from ductjax.controllers import CONTROLLERS, ControlInfo, Controller  # noqa: E402
from ductjax.jaxsetup import PrecisionError, configure, require_x64  # noqa: E402
from ductjax.metrics import METRIC_NAMES, Metrics  # noqa: E402
from ductjax.params import ControllerParams, Gains, GainSet, PlantParams, SensorParams, TimeGrid  # noqa: E402,E501
from ductjax.plant import PlantState  # noqa: E402
from ductjax.reference import PATHS, RefSample  # noqa: E402
from ductjax.rollout import SIGNAL_NAMES, Signals, rollout  # noqa: E402
from ductjax.store import Results, ResultsError, open_results  # noqa: E402
from ductjax.study import run_study, simulate  # noqa: E402

__all__ = [
    "CONTROLLERS",
    "ControlInfo",
    "Controller",
    "ControllerParams",
    "Gains",
    "GainSet",
    "METRIC_NAMES",
    "Metrics",
    "PATHS",
    "PrecisionError",
    "PlantParams",
    "PlantState",
    "RefSample",
    "Results",
    "ResultsError",
    "SIGNAL_NAMES",
    "SensorParams",
    "Signals",
    "StudyConfig",
    "StudyError",
    "TimeGrid",
    "configure",
    "load_study",
    "open_results",
    "require_x64",
    "rollout",
    "run_study",
    "simulate",
]
