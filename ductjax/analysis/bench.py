"""``ductjax bench``: the engine against its peers on the same closed loop.

Every peer runs the backstepping controller on the nominal plant, with its time-varying CM
shift, for ``batch`` trajectories of ``horizon`` seconds: dt = 0.01 s, ``substeps`` classical
RK4 steps per period, torques held (docs/model.md §5). The brush disturbance is **zero** in every peer
(``disturbance_fraction = 0``), so that they agree without sharing a random stream; the engine
still draws it (and multiplies it by 0), as a study would. Trajectory i starts on the
reference like every other but has its own arm phase 2 pi i / batch, so the batch's
trajectories differ. The peers are listed in :data:`ductjax.engine._peers.PEERS`.

Each peer runs in its own child process, one after another, so that its peak RSS is its own.
The figures:

    steps_per_s     batch x control steps x substeps / wall time of a steady run (best of
                    ``repeat``, after a warm-up); for scipy, a few trajectories timed and the
                    time scaled to the batch
    ratio           steps_per_s / that of ductjax-f64
    compile_s       JAX: first call minus steady call; numba: the first call on one
                    trajectory of one step; none for NumPy and scipy
    peak_rss_mb     the child's peak RSS (VmHWM; see ``_peers._child.peak_rss_mb`` for why
                    not ru_maxrss, which the JSON keeps as ``ru_maxrss_mb``)
    metrics         every metric of docs/model.md §7 per timed trajectory; the table shows trajectory 0

Agreement: each peer's metrics are compared with ductjax-f64's on the same trajectories; the
largest relative difference must stay within the peer's tolerance (:data:`TOLERANCES`), else
the command prints why and exits with status 1.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from ductjax.base.jaxsetup import usable_cores
from ductjax.base.progress import Progress, silent

__all__ = [
    "bench_spec",
    "run_bench",
    "compare",
    "format_report",
    "machine_info",
    "TOLERANCES",
    "SCHEMA",
]

SCHEMA = "ductjax-bench/1"

#: largest relative difference from ductjax-f64 that a peer may show, per metric. The RK4
#: peers run the same arithmetic in float64 and agree to rounding (~1e-9 at worst, vel_rms).
#: scipy's tight RK45 converges to the exact solution, off the engine's RK4 by its truncation
#: error (2.6e-5 of pos_rms, see ``_peers.scipy_port``). float32 is checked loosely, for a
#: wrong model rather than for drift: its positions accumulate rounding (X ~ 1 m against
#: tracking errors ~ 1e-4 m), which put pos_rms 1.5% off at batch 1024, horizon 10 s. The 1%
#: aim is tests/test_float32.py's to hold; the bench reports the figure.
TOLERANCES: dict[str, float] = {"ductjax-f32": 5e-2, "scipy": 1e-4}
DEFAULT_TOLERANCE = 1e-6
#: metrics float32 is checked on. pos_final and pos_ss (one sample, a short window) carry the
#: position rounding undamped (13% and 10% above); vel_rms is a difference of nearly equal
#: speeds (v_c1 - v) at the level of float32 rounding. All are reported, these are checked.
F32_CHECKED = ("pos_rms", "pos_max", "heading_rms", "omega_rms", "effort", "tau_peak")
TABLE_METRICS = (("pos_rms", "m"), ("pos_max", "m"), ("effort", "N^2 m^2 s"), ("tau_peak", "N m"))


def bench_spec(
    batch: int, horizon: float, substeps: int = 10, *, repeat: int = 1, scipy_trajectories: int = 2
) -> dict[str, Any]:
    """The closed loop every peer runs, as plain values (the children get it as JSON)."""
    import dataclasses

    from ductjax.model.config import load_study

    cfg = load_study(
        {
            "study": {"name": "bench"},
            "time": {"horizon": horizon, "substeps": substeps},
            "brush": {"disturbance_fraction": 0.0},
            "uncertainty": {},
        }
    )
    return {
        "batch": batch,
        "n_steps": cfg.time.n_steps,
        "dt": cfg.time.control_dt,
        "substeps": cfg.time.substeps,
        "horizon": cfg.time.horizon,
        "plant": dataclasses.asdict(cfg.plant),
        "gains": dataclasses.asdict(cfg.gains),
        "reference": dataclasses.asdict(cfg.reference),
        "study_toml": cfg.to_toml(),
        "repeat": repeat,
        "scipy_trajectories": scipy_trajectories,
    }


# Loads ductjax/engine/_peers as the top-level package ``_peers`` without running ductjax/__init__
# (which imports JAX), so that the NumPy, scipy and numba children report their own RSS.
_BOOT = """\
import importlib.util, sys
spec = importlib.util.spec_from_file_location("_peers", {init!r}, submodule_search_locations=[{pkg!r}])
mod = importlib.util.module_from_spec(spec); sys.modules["_peers"] = mod; spec.loader.exec_module(mod)
from _peers._child import main
sys.exit(main(sys.argv[1:]))
"""


def _run_child(peer: str, spec_path: Path, out_path: Path) -> dict[str, Any]:
    peers_dir = Path(__file__).resolve().parents[1] / "engine" / "_peers"
    root = str(peers_dir.parents[2])  # where ``import ductjax`` finds this checkout
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    boot = _BOOT.format(init=str(peers_dir / "__init__.py"), pkg=str(peers_dir))
    proc = subprocess.run(
        [sys.executable, "-c", boot, peer, str(spec_path), str(out_path)],
        env=env,
        capture_output=True,
        text=True,
    )
    if out_path.exists():
        result = json.loads(out_path.read_text())
    else:
        result = {"error": f"child exited with status {proc.returncode}"}
    if "error" in result:
        result["stderr"] = proc.stderr[-4000:]
    return result


def _available(peer: str) -> bool:
    import importlib.util

    from ductjax.engine._peers import REQUIRES

    need = REQUIRES.get(peer)
    return need is None or importlib.util.find_spec(need) is not None


def compare(peer: str, result: dict[str, Any], reference: dict[str, Any]) -> dict[str, Any]:
    """Largest relative difference per metric from the reference peer's metrics on the same
    trajectories, the tolerance and whether it holds (status must match exactly)."""
    import numpy as np

    idx = np.asarray(result["indices"])
    ref_idx = {int(i): row for row, i in enumerate(reference["indices"])}
    rows = np.array([ref_idx[int(i)] for i in idx])
    tol = TOLERANCES.get(peer, DEFAULT_TOLERANCE)
    diffs = {}
    for m, values in result["metrics"].items():
        if m == "status":
            continue
        a = np.asarray(values, np.float64)
        b = np.asarray(reference["metrics"][m], np.float64)[rows]
        scale = np.maximum(np.abs(b), np.finfo(np.float64).tiny)
        diffs[m] = float(np.max(np.abs(a - b) / scale))
    checked = F32_CHECKED if peer == "ductjax-f32" else tuple(diffs)
    worst = max(checked, key=lambda m: diffs[m])
    status_ok = np.array_equal(
        np.asarray(result["metrics"]["status"]), np.asarray(reference["metrics"]["status"])[rows]
    )
    agrees = status_ok and all(np.isfinite(diffs[m]) and diffs[m] <= tol for m in checked)
    return {
        "max_rel_diff": diffs,
        "checked": list(checked),
        "worst_metric": worst,
        "max_rel_diff_checked": diffs[worst],
        "tolerance": tol,
        "status_equal": status_ok,
        "agrees": bool(agrees),
    }


def machine_info() -> dict[str, Any]:
    """CPU, cores, load and versions, for the report."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for pkg in ("jax", "jaxlib", "numpy", "scipy", "numba", "llvmlite"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {
        "cpu_model": cpu,
        "cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "env": {
            k: os.environ[k]
            for k in ("XLA_FLAGS", "NUMBA_NUM_THREADS", "OMP_NUM_THREADS")
            if k in os.environ
        },
    }


def run_bench(
    batch: int = 1024,
    horizon: float = 10.0,
    substeps: int = 10,
    *,
    peers: Sequence[str] | None = None,
    repeat: int = 1,
    scipy_trajectories: int = 2,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run every peer in its own process and return the report (see the module docstring);
    ``progress`` (silent if None) shows the phase ``peers``, one step per peer run."""
    from ductjax.engine._peers import PEERS, REFERENCE_PEER

    peers = list(PEERS) if peers is None else list(peers)
    unknown = [p for p in peers if p not in PEERS]
    if unknown:
        raise ValueError(f"unknown peer(s) {', '.join(unknown)} (allowed: {', '.join(PEERS)})")
    order = [REFERENCE_PEER] + [p for p in PEERS if p in peers and p != REFERENCE_PEER]
    spec = bench_spec(
        batch, horizon, substeps, repeat=repeat, scipy_trajectories=scipy_trajectories
    )
    steps = batch * spec["n_steps"] * spec["substeps"]
    load_before = os.getloadavg()
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="ductjax-bench-") as tmp:
        spec_path = Path(tmp) / "spec.json"
        spec_path.write_text(json.dumps(spec))
        prog = silent(progress)
        prog.phase("peers", len(order), "peer")
        for peer in order:
            module, dtype, description = PEERS[peer]
            entry: dict[str, Any] = {"peer": peer, "description": description, "dtype": dtype}
            if not _available(peer):
                results[peer] = entry | {
                    "status": "skipped",
                    "reason": f"{PEERS[peer][0]} needs the bench extra",
                }
                prog.update(peer=peer, status="skipped")
                continue
            t0 = time.perf_counter()
            res = _run_child(peer, spec_path, Path(tmp) / f"{peer}.json")
            entry["process_s"] = time.perf_counter() - t0
            if "error" in res:
                results[peer] = entry | {
                    "status": "error",
                    "error": res["error"],
                    "stderr": res.get("stderr", ""),
                }
                prog.update(peer=peer, status="error")
                continue
            entry |= {
                "status": "ok",
                "wall_s": res["wall_s"],
                "compile_s": res["compile_s"],
                "peak_rss_mb": res["peak_rss_mb"],
                "ru_maxrss_mb": res["ru_maxrss_mb"],
                "steps_per_s": steps / res["wall_s"],
                "indices": res["indices"],
                "extra": res.get("extra", {}),
                "all_metrics": res["metrics"],
            }
            results[peer] = entry
            prog.update(peer=peer, status="ok", wall_s=float(res["wall_s"]))
        prog.end()
    ref = results[REFERENCE_PEER]
    for peer, entry in results.items():
        if entry["status"] != "ok":
            continue
        if ref["status"] == "ok":
            entry["ratio"] = entry["steps_per_s"] / ref["steps_per_s"]
            entry["agreement"] = compare(
                peer,
                {"indices": entry["indices"], "metrics": entry["all_metrics"]},
                {"indices": ref["indices"], "metrics": ref["all_metrics"]},
            )
        row0 = entry["indices"].index(0)
        entry["metrics"] = {m: v[row0] for m, v in entry["all_metrics"].items()}
    for entry in results.values():
        entry.pop("all_metrics", None)
        entry.pop("indices", None)
    ok = ref["status"] == "ok" and all(
        e["status"] == "skipped" or (e["status"] == "ok" and e["agreement"]["agrees"])
        for e in results.values()
    )
    return {
        "schema": SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info()
        | {"loadavg_before": list(load_before), "loadavg_after": list(os.getloadavg())},
        "setup": {
            k: spec[k]
            for k in (
                "batch",
                "horizon",
                "n_steps",
                "dt",
                "substeps",
                "repeat",
                "scipy_trajectories",
            )
        }
        | {
            "rk4_steps": steps,
            "controller": "backstepping",
            "plant": "nominal",
            "disturbance_fraction": 0.0,
            "arm_phase": "2 pi i / batch",
        },
        "reference_peer": REFERENCE_PEER,
        "peers": results,
        "ok": ok,
    }


def _num(x: Any, fmt: str) -> str:
    """``x`` formatted, or a dash as wide as the format's width where x is None."""
    return format(x, fmt) if x is not None else "-".rjust(int(fmt.split(".")[0]))


def format_report(report: dict[str, Any]) -> str:
    """The report as two tables (performance, then trajectory 0's metrics) and notes."""
    s, mach = report["setup"], report["machine"]
    lines = [
        f"ductjax bench: batch {s['batch']}, horizon {s['horizon']:g} s = {s['n_steps']} control "
        f"steps x {s['substeps']} RK4 substeps (dt {s['dt']:g} s), {s['rk4_steps']:.3g} RK4 steps",
        "backstepping, nominal plant, zero brush disturbance, arm_phase 2 pi i / batch",
        "",
        f"{'peer':13s} {'dtype':8s} {'RK4 steps/s':>12s} {'vs f64':>8s} {'compile s':>10s} "
        f"{'wall s':>9s} {'peak RSS MB':>12s} {'max rel diff':>13s} {'tol':>7s}  agrees",
    ]
    notes = []
    for name, e in report["peers"].items():
        if e["status"] != "ok":
            lines.append(
                f"{name:13s} {e['dtype']:8s} {e['status']}: {e.get('reason') or e.get('error')}"
            )
            continue
        a = e.get("agreement", {})
        lines.append(
            f"{name:13s} {e['dtype']:8s} {e['steps_per_s']:12.3e} {_num(e.get('ratio'), '8.3f')} "
            f"{_num(e['compile_s'], '10.2f')} {e['wall_s']:9.3f} {e['peak_rss_mb']:12.0f} "
            f"{_num(a.get('max_rel_diff_checked'), '13.1e')} {_num(a.get('tolerance'), '7.0e')}  "
            f"{'yes' if a.get('agrees') else 'NO'}"
        )
        x = e["extra"]
        if x.get("scaled_to_batch"):
            notes.append(
                f"{name}: {x['timed_trajectories']} of {s['batch']} trajectories timed "
                f"({x['measured_wall_s']:.2f} s), scaled; {x['method']} rtol "
                f"{x['rtol']:g} atol {x['atol']:g}, "
                f"{x['nfev_per_control_step']:.0f} RHS evaluations per control step"
            )
        if "numba_threads" in x:
            notes.append(f"{name}: {x['numba_threads']} threads")
        if a and not a["agrees"]:
            notes.append(
                f"{name}: DISAGREES with {report['reference_peer']}: "
                f"{a['worst_metric']} off by {a['max_rel_diff_checked']:.2e} "
                f"(tolerance {a['tolerance']:.0e}), status equal: {a['status_equal']}"
            )
    lines += [
        "",
        "metrics of trajectory 0 (arm_phase 0)",
        f"{'peer':13s}" + "".join(f"{f'{m} [{u}]':>22s}" for m, u in TABLE_METRICS),
    ]
    for name, e in report["peers"].items():
        if e["status"] == "ok":
            lines.append(
                f"{name:13s}" + "".join(f"{e['metrics'][m]:22.10g}" for m, _ in TABLE_METRICS)
            )
    lb, la = mach["loadavg_before"], mach["loadavg_after"]
    lines += (
        [""]
        + notes
        + [
            f"machine: {mach['cpu_model']}, {mach['cores']} cores ({mach['usable_cores']} usable), "
            f"load average {lb[0]:.2f} before, {la[0]:.2f} after",
            "versions: " + ", ".join(f"{k} {v}" for k, v in mach["versions"].items() if v),
        ]
    )
    return "\n".join(lines)
