"""Wall-clock timing shared by the peers."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

__all__ = ["best_of"]


def best_of(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """(shortest wall time [s] of ``repeat`` calls of ``fn``, the last call's result).

    The minimum, not the mean: on a shared machine, noise only ever adds time."""
    walls, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
    return min(walls), out
