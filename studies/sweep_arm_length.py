"""Sweep the brush-arm length (the amplitude of the CM shift, (m_b/m) l_arm) and compare the
controllers at each value, through ductjax's public API.

    python studies/sweep_arm_length.py [--n-samples 100] [--horizon 60]

Each point is a Monte Carlo study with the default uncertainty except arm_length, which is
fixed at the swept value. Prints a table and saves results/sweep_arm_length/pos_rms.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import ductjax
from ductjax.figures.plots import plot_sweep, save_figure
from ductjax.model.config import DEFAULT_UNCERTAINTY

OUT = Path("results/sweep_arm_length")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-samples", type=int, default=100)
    ap.add_argument("--horizon", type=float, default=60.0)
    ap.add_argument("--values", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.4])
    args = ap.parse_args()
    ductjax.configure()  # float64 and one CPU device per core, before any JAX operation

    uncertainty = {u.name: u.dist.toml() for u in DEFAULT_UNCERTAINTY if u.name != "arm_length"}
    rows = {}
    for value in args.values:
        name = f"arm_length_{value:g}"
        config = ductjax.load_study(
            {
                "study": {"name": name, "n_samples": args.n_samples, "store_errors": False},
                "time": {"horizon": args.horizon},
                "platform": {"arm_length": value},
                "uncertainty": uncertainty,
            }
        )
        out = OUT / f"{name}.h5"
        if not out.exists():  # finished points are kept; a killed sweep resumes
            ductjax.run_study(config, out=out)
        rows[value] = ductjax.open_results(out)

    controllers = next(iter(rows.values())).controllers
    stats = {
        c: {
            q: np.array([r.summary[c]["pos_rms"][q] for r in rows.values()]) for q in ("p50", "p95")
        }
        for c in controllers
    }
    print(
        f"{'arm_length [m]':>15s} {'CM shift amp [mm]':>18s}"
        + "".join(f"{c + ' p50':>24s}{c + ' p95':>24s}" for c in controllers)
        + f"{'ipd wins':>10s}"
    )
    for i, (value, r) in enumerate(rows.items()):
        p = r.config.plant
        amp = 1e3 * p.tool_mass / p.mass * value
        cells = "".join(
            f"{stats[c]['p50'][i]:24.4g}{stats[c]['p95'][i]:24.4g}" for c in controllers
        )
        win = r.paired.get("pos_rms", {}).get("win_rate", float("nan"))
        print(f"{value:15.3g} {amp:18.3g}{cells}{100 * win:9.1f}%")
    fig = plot_sweep(np.array(list(rows)), stats, "brush-arm length l_arm [m]")
    print(f"wrote {save_figure(fig, OUT / 'pos_rms.png')}")


if __name__ == "__main__":
    main()
