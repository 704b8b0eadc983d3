"""Time per element of single elementwise ops under XLA's CPU backend (docs/performance.md,
"The engine itself"): why the float64 sin and cos of the plant were worth replacing.

    taskset -c 0 python studies/elementwise_costs.py [--n 4000000]

Each op is one jitted program over n elements; the best of 5 calls, in ns per element (the
time to write the result is included, about 1-2 ns per element at this size).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import ductjax
from ductjax.model import trig

OPS = {
    "divide": lambda x: 1.0 / (x + 7.0),
    "sqrt": lambda x: jnp.sqrt(jnp.abs(x)),
    "tanh": jnp.tanh,
    "exp": jnp.exp,
    "sin": jnp.sin,
    "cos": jnp.cos,
    "sin and cos": lambda x: (jnp.sin(x), jnp.cos(x)),
    "trig.sincos": trig.sincos,
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4_000_000)
    n = p.parse_args().n
    ductjax.configure()
    rng = np.random.default_rng(0)
    for dtype in (jnp.float64, jnp.float32):
        x = jnp.asarray(rng.uniform(-3.0, 3.0, n), dtype)
        for name, op in OPS.items():
            f = jax.jit(op)
            jax.block_until_ready(f(x))
            best = float("inf")
            for _ in range(5):
                t0 = time.perf_counter()
                jax.block_until_ready(f(x))
                best = min(best, time.perf_counter() - t0)
            print(f"{np.dtype(dtype).name:8s} {name:12s} {best / n * 1e9:6.2f} ns per element")


if __name__ == "__main__":
    main()
