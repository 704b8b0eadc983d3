"""The fixed costs of ``ductjax run``: where a warm run spends its time besides simulating.

    python studies/fixed_costs.py studies/paper_mc.toml [--repeat 3] [--no-report] [--json F]

Each repeat is ``ductjax run STUDY --overwrite -q`` in a child process of its own (the
compilation cache as the environment sets it, so warm after the first run), with the run's
pieces timed from outside: each wrapped in a timer, nothing in the package changed. A phase
is the wall time [s] of its calls, and the CPU time of this process in them (load on a
shared machine stretches the first, less the second); the table shows the best of the
repeats for each. "simulation" is the chunks' engine calls less the compiles inside them;
"compile (trace, lower, load)" is ``programs.compile_ahead``, which on a warm cache traces
and lowers the programs and loads their code; "imports" is the import of the command's
modules before it starts ("report imports": of ``ductjax.figures.report``, before it too). See
docs/performance.md, "Fixed costs of run".
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

#: (phase, module, attribute path) of each timed piece, in the order of a run.
PIECES = [
    ("compile (trace, lower, load)", "ductjax.engine.programs", "compile_ahead"),
    ("chunks (engine calls)", "ductjax.engine.montecarlo", "run_chunk"),
    ("draws for /samples", "ductjax.engine.montecarlo", "draw_samples"),
    ("HDF5: chunks, nominal, traces", "ductjax.store.partial", "PartialStore.save_chunk"),
    ("HDF5: chunks, nominal, traces", "ductjax.store.partial", "PartialStore.save_nominal"),
    ("HDF5: chunks, nominal, traces", "ductjax.store.partial", "PartialStore.save_traces"),
    ("HDF5: load the chunks", "ductjax.store.partial", "PartialStore.load_metrics"),
    ("summary (bootstrap)", "ductjax.analysis.study", "summarize_metrics"),
    ("verdicts", "ductjax.engine.verdicts", "verdict_groups"),
    ("HDF5: the results file", "ductjax.store.partial", "PartialStore.assemble"),
    ("summary text (open, format)", "ductjax.commands.run", "format_summary"),
    ("summary text (open, format)", "ductjax.store", "open_results"),
    ("report", "ductjax.figures.report", "write_report"),
]


class _Timed:
    """A ductjax function with its calls timed into ``times[phase]`` ([wall, cpu] s).

    An object with the function as its ``__wrapped__`` and its own state private, not a
    closure: the executable store's key without tracing describes it by the function it wraps
    (ductjax.engine.program_keys), so the programs keep a key and a warm run loads them
    without tracing, as a plain ``ductjax run`` does. (A closure of this script in a ductjax
    module would leave every program without a key, and each run would trace them all.)"""

    def __init__(self, phase: str, fn, times: dict) -> None:
        functools.update_wrapper(self, fn)
        self._phase, self._fn, self._times = phase, fn, times

    def __call__(self, *a, **k):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return self._fn(*a, **k)
        finally:
            w = self._times.setdefault(self._phase, [0.0, 0.0])
            w[0] += time.perf_counter() - t0
            w[1] += time.process_time() - c0

    def __get__(self, obj, objtype=None):  # a method (PartialStore.save_chunk) binds as one
        return self if obj is None else types.MethodType(self, obj)


def _child(argv: list[str]) -> dict:
    """Run ``ductjax ARGV`` in this process with the pieces timed; phase -> (wall, cpu)."""
    t_start = time.perf_counter()
    c_start = time.process_time()
    import importlib

    import jax  # noqa: F401 - the imports the command makes before it starts

    import ductjax.analysis.study  # noqa: F401
    import ductjax.commands.run  # noqa: F401
    import ductjax.engine.budget  # noqa: F401
    import ductjax.engine.montecarlo  # noqa: F401
    import ductjax.model.config  # noqa: F401
    import ductjax.store.partial  # noqa: F401

    times = {"imports": [time.perf_counter() - t_start, time.process_time() - c_start]}
    t0, c0 = time.perf_counter(), time.process_time()
    import ductjax.figures.report  # noqa: F401

    times["report imports"] = [time.perf_counter() - t0, time.process_time() - c0]

    for phase, module, attr in PIECES:
        owner = importlib.import_module(module)
        *path, name = attr.split(".")
        for p in path:
            owner = getattr(owner, p)
        setattr(owner, name, _Timed(phase, getattr(owner, name), times))
    from ductjax.commands import main

    t0, c0 = time.perf_counter(), time.process_time()
    rc = main(argv)
    times["total"] = [time.perf_counter() - t_start, time.process_time() - c_start]
    times["command"] = [time.perf_counter() - t0, time.process_time() - c0]
    if rc:
        raise SystemExit(rc)
    chunks = times.pop("chunks (engine calls)")
    comp = times.get("compile (trace, lower, load)", [0.0, 0.0])
    times["simulation"] = [chunks[0] - comp[0], chunks[1] - comp[1]]
    named = sum(v[0] for k, v in times.items() if k not in ("total", "command"))
    times["other"] = [times["total"][0] - named, float("nan")]
    return times


def main() -> None:
    if sys.argv[1:2] == ["--child"]:  # one repeat: ductjax's own arguments follow
        print(json.dumps(_child(sys.argv[2:])))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-report", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["run", args.study, "--overwrite", "-q", "--out", str(Path(tmp) / "r.h5")]
        argv += ["--no-report"] if args.no_report else []
        for _ in range(args.repeat):
            load = os.getloadavg()[0]
            out = subprocess.run(
                [sys.executable, __file__, "--child", *argv],
                check=True,
                capture_output=True,
                text=True,
            ).stdout
            runs.append((load, json.loads(out.strip().splitlines()[-1])))
            if args.json:  # after each repeat, so that an interrupted series keeps its runs
                args.json.write_text(json.dumps({"runs": runs}, indent=1))
    phases = list(dict.fromkeys(k for _, r in runs for k in r))
    best = {k: [min(r[k][i] for _, r in runs if k in r) for i in (0, 1)] for k in phases}
    print(f"{'phase':32s} {'wall s':>8s} {'cpu s':>8s}   (best of {len(runs)})")
    for k in phases:
        print(f"{k:32s} {best[k][0]:8.2f} {best[k][1]:8.2f}")
    print("load average (1 min) before each run: " + ", ".join(f"{a:.1f}" for a, _ in runs))
    if args.json:
        args.json.write_text(json.dumps({"best": best, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
