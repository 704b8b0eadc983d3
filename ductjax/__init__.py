"""ductjax: Monte Carlo robustness studies of trajectory-tracking control for a skid-steered
duct-cleaning robot, in JAX.

Public API::

    config = ductjax.load_study("studies/paper_mc.toml")   # or a dict
    path = ductjax.run_study(config, out="results/x/x.h5")
    res = ductjax.open_results(path)                        # numpy arrays + the config
"""

import os

import jax

# Float64 is the default on CPU (docs/model.md §5); float32 studies cast their arrays explicitly.
jax.config.update("jax_enable_x64", True)


def _use_every_core() -> None:
    """Expose one XLA CPU device per core, unless the user chose a count.

    One CPU device runs one computation on one thread, so the engine splits each chunk over
    the local devices (see montecarlo._run). This must happen before JAX starts its backend;
    if it already has, the setting is left as it is.
    """
    if "JAX_NUM_CPU_DEVICES" in os.environ or "device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    try:
        jax.config.update("jax_num_cpu_devices", len(os.sched_getaffinity(0)))
    except (RuntimeError, AttributeError, ValueError):  # backend already up, or no affinity API
        pass


_use_every_core()

__version__ = "0.1.0"

from ductjax.config import StudyConfig, StudyError, load_study  # noqa: E402
from ductjax.controllers import CONTROLLERS, ControlInfo, Controller  # noqa: E402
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
    "load_study",
    "open_results",
    "rollout",
    "run_study",
    "simulate",
]
