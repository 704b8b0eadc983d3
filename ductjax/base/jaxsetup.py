"""JAX configuration: ductjax's computations need float64 (``jax_enable_x64``), and a study
runs fastest with one XLA CPU device per core. ``import ductjax`` changes neither, since both
are process-wide settings of the caller's JAX (docs/model.md §5, "Configuring JAX").

- :func:`configure` is the explicit opt-in: x64 on and one CPU device per core. The command
  line calls it as it starts; a notebook or script calls ``ductjax.configure()`` first.
- :func:`require_x64` is the check at every computing entry point: with x64 off it raises
  :class:`PrecisionError` instead of computing in float32.
"""

from __future__ import annotations

import os
import warnings

from ductjax.base.lazyjax import jax

__all__ = ["PrecisionError", "configure", "device_count", "require_x64"]


class PrecisionError(RuntimeError):
    """A ductjax computation was asked for while JAX's ``jax_enable_x64`` is off."""


_PRECISION_MESSAGE = (
    "ductjax computes in float64 (docs/model.md §5), but JAX's jax_enable_x64 is off, so its "
    "arrays would silently be float32. Call ductjax.configure() (or "
    'jax.config.update("jax_enable_x64", True)) before running anything, or set '
    'JAX_ENABLE_X64=1 in the environment. Float32 studies ([study] dtype = "float32") need it '
    "on as well: the engine casts to float32 explicitly, so x64 is required for every "
    "computation."
)

_warned_device_count = False


def require_x64() -> None:
    """Raise :class:`PrecisionError` unless ``jax_enable_x64`` is on (a config read)."""
    if not jax.config.jax_enable_x64:
        raise PrecisionError(_PRECISION_MESSAGE)


def device_count() -> int:
    """How many devices compute a study: local devices × processes (root attr ``devices``)."""
    return jax.local_device_count() * jax.process_count()


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _user_chose_device_count() -> bool:
    return "JAX_NUM_CPU_DEVICES" in os.environ or "device_count" in os.environ.get("XLA_FLAGS", "")


def configure(*, x64: bool = True, cpu_devices: int | str | None = "all") -> None:
    """Configure this process's JAX for ductjax: float64 on, one XLA CPU device per core.

    One CPU device runs one computation on one thread, so the engine splits each chunk over
    the local devices (``montecarlo.evaluate``); results do not depend on the device count.
    The count can only be set before JAX starts its backend (before the first JAX
    operation); if it has started, the count stays as it is and a warning says so.

    Args:
        x64: turn on ``jax_enable_x64`` (False leaves it as it is; every ductjax
            computation needs it on, see :func:`require_x64`).
        cpu_devices: ``"all"``: one CPU device per core this process may run on, unless the
            user chose a count with ``JAX_NUM_CPU_DEVICES`` or ``XLA_FLAGS=
            --xla_force_host_platform_device_count``; an int: that many; None: leave the
            device count alone.
    """
    global _warned_device_count
    if x64:
        jax.config.update("jax_enable_x64", True)
    if cpu_devices is None:
        return
    if cpu_devices == "all":
        if _user_chose_device_count() or not hasattr(os, "sched_getaffinity"):
            return
        n = usable_cores()
    elif isinstance(cpu_devices, int) and not isinstance(cpu_devices, bool) and cpu_devices > 0:
        n = cpu_devices
    else:
        raise ValueError(f'cpu_devices must be "all", a positive int or None, not {cpu_devices!r}')
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend is already up
        have = len(jax.devices("cpu"))
        if have != n and not _warned_device_count:
            _warned_device_count = True
            warnings.warn(
                f"ductjax.configure(): JAX's backend has already started, so its {have} CPU "
                f"device(s) stay as they are (wanted {n}, one per core). Call "
                "ductjax.configure() before the first JAX operation, or set "
                "JAX_NUM_CPU_DEVICES before starting Python. Results do not depend on the "
                "device count; only the speed does.",
                RuntimeWarning,
                stacklevel=2,
            )
