"""The gradient engine's cost per sample at several batch sizes, on one device
(docs/performance.md, "Gradients on every device, compiled once").

    taskset -c 0 python studies/gradient_costs.py [--controller backstepping]
        [--batches 16,32,64,128,256] [--study studies/paper_mc.toml]

For each batch size it times (after the compile, best of 2) one reverse pass of sensitivity's
objective (``autodiff.batch_metrics`` with ``sensitivity._ok_weighted_sum``), the forward pass
alone, and the two parts of the tuner's two-pass form (``autodiff.batch_pullback``: the
forward pass keeping the reverse pass's residuals, then the pull-back).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

import ductjax


def _best(fn: Callable[[], object], repeat: int = 2) -> float:
    fn()  # compile
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="studies/paper_mc.toml")
    ap.add_argument("--controller", default="backstepping")
    ap.add_argument("--batches", default="16,32,64,128,256")
    args = ap.parse_args()
    ductjax.configure(cpu_devices=1)
    from ductjax.engine import autodiff as ad

    cfg = ductjax.load_study(args.study)
    c = args.controller
    cp = ad.controller_params(cfg, c, cfg.gains_of(c))
    names = (cfg.sensitivity.metric,)
    print(f"{args.study}, {c}, {cfg.time.horizon:g} s, one device")
    for size in map(int, args.batches.split(",")):
        print(_row(cfg, c, cp, names, size))


def _row(cfg, c, cp, names, size) -> str:
    from ductjax.analysis.sensitivity import _ok_weighted_sum
    from ductjax.engine import autodiff as ad

    b = ad.Batch.of(cfg, c, np.arange(size), size=size)
    rev = _best(lambda: ad.batch_metrics(cp, b, names, reduce=_ok_weighted_sum))
    fwd = _best(lambda: ad.batch_metrics(cp, b, names))
    held: list = []
    keep = _best(lambda: held.append(ad.batch_pullback(cp, b, names)))
    pull = _best(lambda: held[-1](np.ones((1, size))))
    return (
        f"  batch {size:4d}: reverse pass {rev:6.2f} s ({1e3 * rev / size:5.1f} ms/sample), "
        f"forward {fwd:5.2f} s; two-pass form: forward + residuals {keep:5.2f} s, "
        f"pull-back {pull:5.2f} s"
    )


if __name__ == "__main__":
    main()
