"""Benchmark a whole study as a user runs it: wall time cold and warm, XLA compile time, RK4
trajectory-steps per second and peak memory; optionally ``ductjax sensitivity`` and
``ductjax tune`` on the same study.

    python studies/benchmark_study.py studies/paper_mc.toml [--n-samples N] [--horizon T]
        [--no-report] [--warm] [--commands sensitivity,tune] [--json FILE]

Every command runs in a child process (``ductjax run ...`` into a temporary directory, the
report included unless ``--no-report``), so its wall time includes start-up, compilation and
the report, and its peak RSS is its own (the kernel's high-water mark ``VmHWM``, read while
it runs). The compilation cache (``DUCTJAX_CACHE_DIR``) is a fresh, empty folder, so the
first run is cold; ``--warm`` runs the study again on the same folder. The compile time is
the sum of the "Finished XLA compilation" times JAX logs (``JAX_LOG_COMPILES=1``) in the
cold run, with the count of rollout compiles. See docs/performance.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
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


def run_child(argv: list[str], cache_dir: Path) -> dict:
    """Run ``python -m ductjax ARGV`` with the cache in ``cache_dir``: wall time [s], peak RSS
    [MB], total XLA compile time [s], the number of XLA compiles and of rollout compiles."""
    env = os.environ | {"DUCTJAX_CACHE_DIR": str(cache_dir), "JAX_LOG_COMPILES": "1"}
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "ductjax", *argv],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
            text=True,
        )
        peak = 0.0
        while proc.poll() is None:
            peak = max(peak, _hwm_mb(proc.pid))
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        err.seek(0)
        log = err.read()
    if proc.returncode != 0:
        sys.exit(f"ductjax {' '.join(argv)} failed: {log[-3000:]}")
    compiled, loaded, hit = [], [], False
    for line in log.splitlines():  # a cache hit logs a line, then "Finished" for its load
        if "Persistent compilation cache hit" in line:
            hit = True
        elif m := _COMPILED.search(line):
            (loaded if hit else compiled).append((m.group(1), float(m.group(2))))
            hit = False
    return {
        "wall_s": wall,
        "peak_rss_mb": peak,
        "compile_s": sum(t for _, t in compiled),
        "xla_compiles": len(compiled),
        "cache_hits": len(loaded),
        "rollout_compiles": sum(1 for name, _ in compiled if name == "batch_rollout"),
    }


_COMPILED = re.compile(r"Finished XLA compilation of jit\(([^)]*)\) in ([0-9.eE+-]+) sec")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study")
    ap.add_argument("--n-samples", type=int)
    ap.add_argument("--horizon", type=float)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-report", action="store_true", help="run with --no-report")
    ap.add_argument(
        "--warm", action="store_true", help="run the study a second time on the now warm cache"
    )
    ap.add_argument(
        "--commands",
        help="also time these commands on the study, e.g. "
        "sensitivity,tune (each with a cold cache)",
    )
    args = ap.parse_args()

    import tomllib

    import ductjax
    from ductjax.model.config import to_toml

    raw = tomllib.loads(Path(args.study).read_text())
    if args.n_samples:
        raw.setdefault("study", {})["n_samples"] = args.n_samples
    if args.horizon:
        raw.setdefault("time", {})["horizon"] = args.horizon
    config = ductjax.load_study(raw)

    n_ctrl = len(config.study.controllers)
    steps = config.study.n_samples * n_ctrl * config.time.n_steps * config.time.substeps
    result = {
        "study": args.study,
        "n_samples": config.study.n_samples,
        "controllers": n_ctrl,
        "horizon_s": config.time.horizon,
        "rk4_steps": steps,
        "cpu": next(
            (
                ln.split(":", 1)[1].strip()
                for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")
            ),
            "?",
        ),
        "cores": os.cpu_count(),
    }
    print(
        f"{args.study}: {config.study.n_samples} samples × {n_ctrl} controllers × "
        f"{config.time.horizon:g} s = {steps:.3g} RK4 steps, {result['cores']} cores "
        f"({result['cpu']})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        study = Path(tmp) / "study.toml"
        study.write_text(
            to_toml(dataclasses.replace(config, study=dataclasses.replace(config.study, out="")))
        )
        cache = Path(tmp) / "cache"
        runs = ["cold", "warm"] if args.warm else ["cold"]
        for i, name in enumerate(runs):
            argv = ["run", str(study), "--out", str(Path(tmp) / f"out{i}" / "out.h5")]
            r = run_child(argv + (["--no-report"] if args.no_report else []), cache)
            r["rk4_steps_per_s"] = steps / r["wall_s"]
            result[name] = r
            print(
                f"  run, {name} cache{'' if args.no_report else ', report included'}: "
                f"wall {r['wall_s']:.1f} s, {r['rk4_steps_per_s']:.3g} RK4 steps/s, "
                f"XLA compile {r['compile_s']:.1f} s in {r['xla_compiles']} compiles "
                f"({r['rollout_compiles']} of the rollout, "
                f"{r['cache_hits']} cache hits), peak RSS {r['peak_rss_mb']:.0f} MB"
            )
        for cmd in filter(None, (args.commands or "").split(",")):
            r = run_child(
                [cmd, str(study), "--out", str(Path(tmp) / cmd / "out.h5")],
                Path(tmp) / f"cache-{cmd}",
            )
            result[cmd] = r
            print(
                f"  {cmd}, cold cache: wall {r['wall_s']:.1f} s, XLA compile "
                f"{r['compile_s']:.1f} s in {r['xla_compiles']} compiles, "
                f"peak RSS {r['peak_rss_mb']:.0f} MB"
            )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
