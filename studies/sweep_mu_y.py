"""Sweep the robot's true lateral friction mu_y while the controller keeps its nominal
mu_y = 0.5, through ductjax's public API: how much model mismatch can each controller take?

    python studies/sweep_mu_y.py [--n-samples 100] [--horizon 60]

Each point is a Monte Carlo study with the default uncertainty except mu_y, which the true
plant has at exactly the swept value. Prints a table and saves results/sweep_mu_y/pos_rms.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import ductjax
from ductjax.figures.plots import plot_sweep, save_figure
from ductjax.model.config import DEFAULT_UNCERTAINTY

OUT = Path("results/sweep_mu_y")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-samples", type=int, default=100)
    ap.add_argument("--horizon", type=float, default=60.0)
    ap.add_argument("--values", type=float, nargs="+", default=[0.2, 0.35, 0.5, 0.65, 0.8, 1.0])
    args = ap.parse_args()
    ductjax.configure()  # float64 and one CPU device per core, before any JAX operation

    rows = {}
    for value in args.values:
        name = f"mu_y_{value:g}"
        uncertainty = {u.name: u.dist.toml() for u in DEFAULT_UNCERTAINTY}
        uncertainty["mu_y"] = {"uniform": [value, value]}  # true plant; controller keeps 0.5
        config = ductjax.load_study(
            {
                "study": {"name": name, "n_samples": args.n_samples, "store_errors": False},
                "time": {"horizon": args.horizon},
                "uncertainty": uncertainty,
            }
        )
        out = OUT / f"{name}.h5"
        if not out.exists():  # finished points are kept; a killed sweep resumes
            ductjax.run_study(config, out=out)
        rows[value] = ductjax.open_results(out)

    first = next(iter(rows.values()))
    controllers, nominal = first.controllers, first.config.plant.mu_y
    stats = {
        c: {
            q: np.array([r.summary[c]["pos_rms"][q] for r in rows.values()]) for q in ("p50", "p95")
        }
        for c in controllers
    }
    print(f"controller's nominal mu_y = {nominal:g}")
    print(
        f"{'true mu_y':>10s}"
        + "".join(f"{c + ' p50':>24s}{c + ' p95':>24s}" for c in controllers)
        + f"{'ipd wins':>10s}"
    )
    for i, (value, r) in enumerate(rows.items()):
        cells = "".join(
            f"{stats[c]['p50'][i]:24.4g}{stats[c]['p95'][i]:24.4g}" for c in controllers
        )
        win = r.paired.get("pos_rms", {}).get("win_rate", float("nan"))
        print(f"{value:10.3g}{cells}{100 * win:9.1f}%")
    fig = plot_sweep(np.array(list(rows)), stats, "true lateral friction μ_y [-]", nominal=nominal)
    print(f"wrote {save_figure(fig, OUT / 'pos_rms.png')}")


if __name__ == "__main__":
    main()
