"""A/B of engine variants in one process: each variant compiled afresh, the timed calls
interleaved, the best of ``--repeat`` kept (docs/performance.md, "The engine itself").

    taskset -c 0 python studies/engine_ab.py base libm unroll=1 libm+unroll=1 \\
        opt:xla_cpu_prefer_vector_width=512 [--controller backstepping_ipd] [--batch 128]
        [--horizon 20] [--repeat 6]

A variant is ``base`` (the engine as committed) or ``+``-joined parts:

    libm            XLA's sin and cos in place of ductjax.trig (the engine before it)
    unroll=N        N RK4 substeps per iteration of the substep loop (committed: 2)
    opt:FLAG=VALUE  an XLA compiler option for this program only

It runs ``montecarlo.batch_rollout`` on the study's first ``batch`` samples on one device
and prints RK4 steps/s per core, the speed-up over the first variant and whether the
metrics are bitwise those of the first variant (else their largest relative difference).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import ductjax
from ductjax import montecarlo as mc
from ductjax import trig
from ductjax.config import load_study
from ductjax.plant import SUBSTEP_UNROLL
from ductjax.rollout import e_pos_only


def _parse(variant: str) -> tuple[bool, int, dict[str, Any]]:
    libm, unroll, opts = False, SUBSTEP_UNROLL, {}
    for part in variant.split("+"):
        if part == "base":
            continue
        if part == "libm":
            libm = True
        elif part.startswith("unroll="):
            unroll = int(part.split("=", 1)[1])
        elif part.startswith("opt:"):
            key, value = part[4:].split("=", 1)
            opts[key] = {"true": True, "false": False}.get(value, value)
            if isinstance(opts[key], str) and value.lstrip("-").isdigit():
                opts[key] = int(value)
        else:
            raise SystemExit(f"unknown variant part {part!r}")
    return libm, unroll, opts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("variants", nargs="+")
    p.add_argument("--study", default="studies/paper_mc.toml")
    p.add_argument("--controller", default="backstepping_ipd")
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--repeat", type=int, default=6)
    a = p.parse_args()
    ductjax.configure()
    cfg = load_study(a.study)
    cfg = dataclasses.replace(cfg, time=dataclasses.replace(cfg.time, horizon=a.horizon))
    grid, c, dtype = mc.time_grid(cfg), cfg.controller(a.controller), mc.dtype_of(cfg)
    keys, draws = mc._study_draws(cfg, np.arange(a.batch))
    args = (
        mc.plant_batch(cfg, draws, a.batch),
        mc.controller_params(cfg, c),
        mc.cast(cfg.reference, dtype),
        keys,
        mc.sensor_params(cfg),
    )
    fast_sincos = trig.sincos
    exes, outs = {}, {}
    for v in a.variants:
        libm, unroll, opts = _parse(v)
        trig.sincos = (lambda x: (jnp.sin(x), jnp.cos(x))) if libm else fast_sincos
        jax.clear_caches()

        def program(*xs: Any, unroll: int = unroll) -> Any:
            return mc.batch_rollout(*xs, controller=c, grid=grid, observe=e_pos_only, unroll=unroll)

        t0 = time.perf_counter()
        exes[v] = jax.jit(program).lower(*args).compile(compiler_options=opts or None)
        print(f"{v}: compiled in {time.perf_counter() - t0:.2f} s", flush=True)
        outs[v] = jax.block_until_ready(exes[v](*args))[0]
    trig.sincos = fast_sincos
    best = dict.fromkeys(a.variants, float("inf"))
    for _ in range(a.repeat):
        for v in a.variants:
            t0 = time.perf_counter()
            jax.block_until_ready(exes[v](*args))
            best[v] = min(best[v], time.perf_counter() - t0)
    steps = a.batch * grid.n_steps * grid.substeps
    first = a.variants[0]
    for v in a.variants:
        pairs = [(np.asarray(x), np.asarray(y)) for x, y in zip(outs[v], outs[first])]
        same = all(np.array_equal(x, y) for x, y in pairs)
        rel = max(
            float(np.nanmax(np.abs(x - y) / np.maximum(np.abs(y), 1e-300)))
            for x, y in pairs
            if x.dtype.kind == "f"
        )
        bits = "bitwise equal" if same else f"largest relative difference {rel:.1e}"
        print(
            f"{v:40s} {best[v]:.4f} s  {steps / best[v]:.3e} RK4 steps/s  "
            f"{best[first] / best[v]:.2f}x  {bits}"
        )


if __name__ == "__main__":
    main()
