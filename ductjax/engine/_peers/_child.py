"""Run one peer in this process and write its result as JSON: ``_child PEER SPEC OUT``.

The harness starts one such process per peer, so that ``ru_maxrss`` is that peer's own peak
RSS. It is started with this package importable as the top-level ``_peers``, so that the
NumPy, scipy and numba peers never import ductjax, and hence JAX.
"""

from __future__ import annotations

import importlib
import json
import resource
import traceback

import numpy as np

from . import PEERS


def run_peer(peer: str, spec: dict) -> dict:
    """Result of one peer: wall_s, compile_s, indices, metrics (name -> list), extra."""
    module, dtype, _ = PEERS[peer]
    mod = importlib.import_module(f"{__package__}.{module}")
    kwargs = {"repeat": int(spec.get("repeat", 1))}
    if module == "engine":
        kwargs["dtype"] = dtype
    if module == "scipy_port":
        kwargs["trajectories"] = int(spec.get("scipy_trajectories", 2))
    return mod.run(spec, **kwargs)


def _jsonable(result: dict) -> dict:
    out = dict(result)
    out["metrics"] = {k: np.asarray(v).tolist() for k, v in result["metrics"].items()}
    return out


def peak_rss_mb() -> tuple[float, float]:
    """(peak RSS of this process image, ru_maxrss) [MiB].

    ru_maxrss is not this program's own: Linux folds the high-water mark of the address space
    that exec replaced into it, and subprocess forks (or vforks) the harness, which holds JAX,
    so every child would report at least the harness's RSS. VmHWM of /proc/self/status is
    the high-water mark of the address space this exec created; it is used where it exists.
    """
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0, maxrss
    except OSError:
        pass
    return maxrss, maxrss


def main(argv: list[str]) -> int:
    peer, spec_path, out_path = argv
    with open(spec_path) as f:
        spec = json.load(f)
    try:
        result = _jsonable(run_peer(peer, spec))
    except Exception as exc:  # reported as data: one failing peer must not stop the others
        result = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
    result["peak_rss_mb"], result["ru_maxrss_mb"] = peak_rss_mb()
    with open(out_path, "w") as f:
        json.dump(result, f)
    return 0 if "error" not in result else 1
