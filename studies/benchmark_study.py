"""Benchmark a whole study as a user runs it: wall time, RK4 trajectory-steps per second,
compile time and peak memory.

    python studies/benchmark_study.py studies/paper_mc.toml [--n-samples N] [--horizon T]

The study runs in a child process (``ductjax run ... --no-report`` into a temporary
directory), so its wall time includes start-up and compilation, and its peak RSS is its own
(the kernel's high-water mark ``VmHWM``, read while it runs). Compile time is measured apart,
in this process, with JAX's ahead-of-time API on the study's chunk shape.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _hwm_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def compile_seconds(config) -> dict[str, float]:
    """Seconds to trace and compile one chunk's program, per controller."""
    import numpy as np

    from ductjax import montecarlo as mc
    from ductjax.params import cast
    from ductjax.rollout import e_pos_only

    out = {}
    piece = min(mc.DEVICE_BATCH, config.study.chunk_size)
    idx = np.arange(piece)
    plants = mc.plant_batch(config, mc.draw_samples(config, idx), piece)
    _, keys = mc.sample_keys(config.study.seed, idx)
    for c in config.controllers():
        t0 = time.perf_counter()
        mc._batch_jit.lower(
            plants, mc.controller_params(config, c),
            cast(config.reference, mc.dtype_of(config)),
            keys, controller=c, grid=mc.time_grid(config), observe=e_pos_only,
        ).compile()
        out[c.name] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study")
    ap.add_argument("--n-samples", type=int)
    ap.add_argument("--horizon", type=float)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import tomllib

    import ductjax
    from ductjax.config import to_toml

    raw = tomllib.loads(Path(args.study).read_text())
    if args.n_samples:
        raw.setdefault("study", {})["n_samples"] = args.n_samples
    if args.horizon:
        raw.setdefault("time", {})["horizon"] = args.horizon
    config = ductjax.load_study(raw)
    compile_s = compile_seconds(config)

    with tempfile.TemporaryDirectory() as tmp:
        study = Path(tmp) / "study.toml"
        study.write_text(to_toml(dataclasses.replace(
            config, study=dataclasses.replace(config.study, out=""))))
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-m", "ductjax", "run", str(study), "--out",
             str(Path(tmp) / "out.h5"), "--no-report"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        peak = 0.0
        while proc.poll() is None:
            peak = max(peak, _hwm_mb(proc.pid))
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.exit(f"study failed: {proc.stderr.read()}")

    n_ctrl = len(config.study.controllers)
    steps = config.study.n_samples * n_ctrl * config.time.n_steps * config.time.substeps
    import jax

    result = {
        "study": args.study,
        "n_samples": config.study.n_samples,
        "controllers": n_ctrl,
        "horizon_s": config.time.horizon,
        "rk4_steps": steps,
        "wall_s": wall,
        "rk4_steps_per_s": steps / wall,
        "compile_s": compile_s,
        "peak_rss_mb": peak,
        "devices": jax.local_device_count(),
        "cpu": next((ln.split(":", 1)[1].strip() for ln in
                     Path("/proc/cpuinfo").read_text().splitlines()
                     if ln.startswith("model name")), "?"),
        "cores": os.cpu_count(),
    }
    print(f"{args.study}: {config.study.n_samples} samples × {n_ctrl} controllers × "
          f"{config.time.horizon:g} s = {steps:.3g} RK4 steps")
    print(f"  wall {wall:.1f} s (start-up and compile included), "
          f"{steps / wall:.3g} RK4 steps/s")
    print("  compile " + ", ".join(f"{c} {s:.1f} s" for c, s in compile_s.items()))
    print(f"  peak RSS {peak:.0f} MB, {result['devices']} CPU devices on {result['cores']} cores"
          f" ({result['cpu']})")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
