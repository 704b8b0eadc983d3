"""A/B of engine variants in one process: each variant compiled afresh, the timed calls
interleaved, the best of ``--repeat`` kept (docs/performance.md, "The engine itself").

    taskset -c 0 python studies/engine_ab.py base libm unroll=1 libm+unroll=1 \\
        opt:xla_cpu_prefer_vector_width=512 [--controller backstepping_ipd] [--batch 128]
        [--horizon 20] [--repeat 6]

A variant is ``base`` (the engine as committed) or ``+``-joined parts:

    libm            XLA's sin and cos in place of ductjax.model.trig (the engine before it)
    unroll=N        N RK4 substeps per iteration of the substep loop (committed: 2)
    opt:FLAG=VALUE  an XLA compiler option for this program only
    threefry        the brush force's fold_in and uniform draw as unrolled threefry2x32
                    arithmetic (the same bits: JAX's CPU lowering runs the 5 rounds as a
                    while loop, two per control step)
    xy-complex      X and Y carried as one complex number through the substep loop, so that
                    one fused kernel computes both from one sin/cos evaluation per stage
                    (XLA's CPU fusion otherwise recomputes sincos in the X and the Y kernel)
    batch=N         N samples in this variant's call (default ``--batch``)
    recip-eps       1/friction_eps taken once per control period, before the substep loop,
                    and multiplied in the smoothed signs (other bits)
    recip           the same, and 1/mass and 1/inertia too (other bits)
    barrier         with recip or recip-eps: an optimization_barrier on each tanh
    tanh-exp        tanh(u) as 1 - 2 / (exp(2u) + 1) (other bits)
    fakesincos      sin x ~ x, cos x ~ 1 - x^2/2: wrong numbers, sizes what the stage
                    angles' sin and cos cost

It runs ``montecarlo.batch_rollout`` on the study's first ``batch`` samples on one device
and prints RK4 steps/s per core, the speed-up over the first variant and whether the
metrics are bitwise those of the first variant (else their largest relative difference;
variants of another batch size are compared on the samples they share).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import ductjax
from ductjax.engine import montecarlo as mc
from ductjax.model import trig
from ductjax.model.config import load_study
from ductjax.model.plant import SUBSTEP_UNROLL, PlantState, cm_shift, rk4_step
from ductjax.model.rollout import e_pos_only

_rollout = importlib.import_module("ductjax.model.rollout")  # the module, not the function
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k1: Any, k2: Any, x1: Any, x2: Any) -> tuple[Any, Any]:
    """JAX's threefry2x32 hash (jax._src.random.threefry2x32, unrolled form) on uint32."""

    def rotl(x: Any, d: int) -> Any:
        return jax.lax.shift_left(x, jnp.uint32(d)) | jax.lax.shift_right_logical(
            x, jnp.uint32(32 - d)
        )

    ks = (k1, k2, k1 ^ k2 ^ jnp.uint32(0x1BD11BDA))
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = x1 ^ rotl(x2, r)
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x1, x2


def _brush_force_threefry(p: Any, key: Any, k: Any) -> Any:
    """``disturbance.brush_force`` with fold_in and uniform written out (the same bits)."""
    kd = jax.random.key_data(key)
    a, b = _threefry2x32(kd[0], kd[1], jnp.uint32(0), jnp.asarray(k).astype(jnp.uint32))
    b1, b2 = _threefry2x32(a, b, jnp.zeros(2, jnp.uint32), jnp.arange(2, dtype=jnp.uint32))
    bits = jax.lax.shift_right_logical(b1 ^ b2, jnp.uint32(9)) | jnp.uint32(0x3F800000)
    unit = jax.lax.bitcast_convert_type(bits, jnp.float32) - jnp.float32(1.0)
    unit = jax.lax.max(jnp.float32(-1.0), unit * jnp.float32(2.0) + jnp.float32(-1.0))
    dtype = jnp.result_type(p.pressing_force)
    return unit.astype(dtype) * (p.disturbance_fraction * p.pressing_force)


def _integrate_xy_complex(p, s, tau, d, t0, dt, substeps, unroll=SUBSTEP_UNROLL):
    """``plant.integrate`` with X + iY as one carried number (the same arithmetic)."""
    h = dt / substeps
    times = t0 + (0.5 * h) * jnp.arange(2 * substeps + 1, dtype=jnp.result_type(dt))
    dcm = cm_shift(p, times)
    stages = (dcm[0:-1:2], dcm[1::2], dcm[2::2])

    def body(carry, dcm_j):
        z, phi, v, omega = carry
        state = PlantState(X=jnp.real(z), Y=jnp.imag(z), phi=phi, v=v, omega=omega)
        new = rk4_step(p, state, tau, d=d, h=h, dcm=dcm_j)
        return (jax.lax.complex(new.X, new.Y), new.phi, new.v, new.omega), None

    carry = (jax.lax.complex(s.X, s.Y), s.phi, s.v, s.omega)
    (z, phi, v, omega), _ = jax.lax.scan(body, carry, stages, unroll=unroll)
    return PlantState(X=jnp.real(z), Y=jnp.imag(z), phi=phi, v=v, omega=omega)


def _tanh_exp(u: Any) -> Any:
    """tanh(u) as 1 - 2 / (exp(2u) + 1), one exp and one division (other bits)."""
    return 1.0 - 2.0 / (jnp.exp(2.0 * u) + 1.0)


def _integrate_recip(p, s, tau, d, t0, dt, substeps, unroll=SUBSTEP_UNROLL, *, which, barrier):
    """``plant.integrate`` with divisors of the RK4 stage inverted once per control period,
    before the substep loop, and multiplied in each stage (other bits): ``which`` is "eps"
    (the smoothed signs' 1/friction_eps) or "all" (also 1/mass and 1/inertia). ``barrier``
    puts ``jax.lax.optimization_barrier`` on each tanh, to hold XLA's kernels where the
    divisions held them. Written for the paper's model (no load transfer)."""
    h = dt / substeps
    times = t0 + (0.5 * h) * jnp.arange(2 * substeps + 1, dtype=jnp.result_type(dt))
    dcm = cm_shift(p, times)
    stages = (dcm[0:-1:2], dcm[1::2], dcm[2::2])
    inv_eps = 1.0 / p.friction_eps

    def per_mass(x: Any, m: Any) -> Any:
        return x * (1.0 / m) if which == "all" else x / m

    def sign(x: Any) -> Any:
        y = jnp.tanh(x * inv_eps)
        return jax.lax.optimization_barrier(y) if barrier else y

    def f(s: PlantState, dcm_t: Any) -> PlantState:  # plant.dynamics, term by term
        half_W = 0.5 * p.track
        W_R, W_L = half_W + dcm_t, half_W - dcm_t
        side_load = 0.5 * p.mu_x * p.mass * p.gravity
        R_R = side_load * sign(s.v + s.omega * W_R)
        R_L = side_load * sign(s.v - s.omega * W_L)
        half_L = 0.5 * p.length
        M_lat = p.mu_y * p.mass * p.gravity * half_L * sign(s.omega * half_L)
        inv_r = 1.0 / p.wheel_radius
        force = (tau[0] + tau[1]) * inv_r - (R_R + R_L) + d[0] + d[1]
        M_r = M_lat + W_R * R_R - W_L * R_L
        moment = (W_R * tau[0] - W_L * tau[1]) * inv_r - M_r + W_R * d[0] - W_L * d[1]
        sin_phi, cos_phi = trig.sincos(s.phi)
        return PlantState(
            s.v * cos_phi, s.v * sin_phi, s.omega, per_mass(force, p.mass),
            per_mass(moment, p.inertia),
        )  # fmt: skip

    def ax(a: Any, x: PlantState, y: PlantState) -> PlantState:
        return PlantState(*(yi + a * xi for xi, yi in zip(x, y)))

    def body(s: PlantState, dcm_j: Any) -> tuple[PlantState, None]:
        d0, dh, d1 = dcm_j
        k1 = f(s, d0)
        k2 = f(ax(0.5 * h, k1, s), dh)
        k3 = f(ax(0.5 * h, k2, s), dh)
        k4 = f(ax(h, k3, s), d1)
        ks = zip(s, k1, k2, k3, k4)
        return PlantState(
            *(x + (h / 6.0) * (a + 2.0 * b + 2.0 * c + e) for x, a, b, c, e in ks)
        ), None

    s, _ = jax.lax.scan(body, s, stages, unroll=unroll)
    return s


_FLAGS = ("threefry", "xy-complex", "recip", "recip-eps", "barrier", "tanh-exp", "fakesincos")


def _parse(variant: str, batch: int) -> tuple[bool, int, dict[str, Any], set[str], int]:
    libm, unroll, opts, flags = False, SUBSTEP_UNROLL, {}, set()
    for part in variant.split("+"):
        if part == "base":
            continue
        if part == "libm":
            libm = True
        elif part in _FLAGS:
            flags.add(part)
        elif part.startswith("batch="):
            batch = int(part.split("=", 1)[1])
        elif part.startswith("unroll="):
            unroll = int(part.split("=", 1)[1])
        elif part.startswith("opt:"):
            key, value = part[4:].split("=", 1)
            opts[key] = {"true": True, "false": False}.get(value, value)
            if isinstance(opts[key], str) and value.lstrip("-").isdigit():
                opts[key] = int(value)
        else:
            raise SystemExit(f"unknown variant part {part!r}")
    return libm, unroll, opts, flags, batch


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

    def batch_args(n: int) -> tuple:
        keys, draws = mc._study_draws(mc.prepare(cfg), np.arange(n))
        return (
            mc.plant_batch(cfg, draws, n),
            mc.controller_params(cfg, c),
            mc.cast(cfg.reference, dtype),
            keys,
            mc.sensor_params(cfg),
        )

    fast_sincos, tanh = trig.sincos, jnp.tanh
    brush_force, integrate = _rollout.brush_force, _rollout.integrate
    exes, outs, args_of, size = {}, {}, {}, {}
    for v in a.variants:
        libm, unroll, opts, flags, size[v] = _parse(v, a.batch)
        args = args_of[v] = batch_args(size[v])
        trig.sincos = (lambda x: (jnp.sin(x), jnp.cos(x))) if libm else fast_sincos
        if "fakesincos" in flags:
            trig.sincos = lambda x: (x, 1.0 - 0.5 * x * x)
        _rollout.brush_force = _brush_force_threefry if "threefry" in flags else brush_force
        _rollout.integrate = _integrate_xy_complex if "xy-complex" in flags else integrate
        if {"recip", "recip-eps"} & flags:
            _rollout.integrate = functools.partial(
                _integrate_recip,
                which="all" if "recip" in flags else "eps",
                barrier="barrier" in flags,
            )
        jnp.tanh = _tanh_exp if "tanh-exp" in flags else tanh
        jax.clear_caches()

        def program(*xs: Any, unroll: int = unroll) -> Any:
            return mc.batch_rollout(*xs, controller=c, grid=grid, observe=e_pos_only, unroll=unroll)

        t0 = time.perf_counter()
        exes[v] = jax.jit(program).lower(*args).compile(compiler_options=opts or None)
        print(f"{v}: compiled in {time.perf_counter() - t0:.2f} s", flush=True)
        outs[v] = jax.block_until_ready(exes[v](*args))[0]
    trig.sincos = fast_sincos
    _rollout.brush_force, _rollout.integrate = brush_force, integrate
    jnp.tanh = tanh
    best = dict.fromkeys(a.variants, float("inf"))
    for _ in range(a.repeat):
        for v in a.variants:
            t0 = time.perf_counter()
            jax.block_until_ready(exes[v](*args_of[v]))
            best[v] = min(best[v], time.perf_counter() - t0)
    first = a.variants[0]
    for v in a.variants:
        steps = size[v] * grid.n_steps * grid.substeps
        n = min(size[v], size[first])
        pairs = [(np.asarray(x)[:n], np.asarray(y)[:n]) for x, y in zip(outs[v], outs[first])]
        same = all(np.array_equal(x, y) for x, y in pairs)
        rel = max(
            float(np.nanmax(np.abs(x - y) / np.maximum(np.abs(y), 1e-300)))
            for x, y in pairs
            if x.dtype.kind == "f"
        )
        bits = "bitwise equal" if same else f"largest relative difference {rel:.1e}"
        print(
            f"{v:40s} {best[v]:.4f} s  {steps / best[v]:.3e} RK4 steps/s  "
            f"{steps / best[v] / (size[first] * grid.n_steps * grid.substeps / best[first]):.2f}x"
            f"  {bits}"
        )


if __name__ == "__main__":
    main()
