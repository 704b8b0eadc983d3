"""``ductjax simulate STUDY.toml``: the nominal run of each controller, ``/nominal`` and the
paper's Figs. 6-7."""

from __future__ import annotations

import argparse

__all__ = ["main", "format_metrics_table"]


def _fmt(v: float) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def format_metrics_table(columns: dict[str, dict[str, float]]) -> str:
    """Metrics side by side: one row per metric, one column per controller."""
    from ductjax.model.metrics import METRIC_NAMES, METRIC_UNITS

    names = list(columns)
    w0 = max(len(m) + len(METRIC_UNITS[m]) + 3 for m in METRIC_NAMES)
    w = max(14, *(len(n) + 2 for n in names))
    lines = ["metric".ljust(w0) + "".join(n.rjust(w) for n in names)]
    for m in METRIC_NAMES:
        label = f"{m} [{METRIC_UNITS[m]}]" if METRIC_UNITS[m] else m
        lines.append(
            label.ljust(w0)
            + "".join(
                _fmt(float(columns[n][m]) if m != "status" else int(columns[n][m])).rjust(w)
                for n in names
            )
        )
    if len(names) == 2 and "pos_rms" in columns[names[0]]:
        a, b = (float(columns[n]["pos_rms"]) for n in names)
        lines.append(f"pos_rms ratio {names[1]}/{names[0]}: {b / a:.3f}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from ductjax.analysis.study import simulate
    from ductjax.figures.plots import nominal_figures, use_study
    from ductjax.model.config import load_study

    config = load_study(args.study)
    out, nominal = simulate(config, args.out, overwrite=args.overwrite, force=args.force)
    use_study(config)
    figs = nominal_figures({c: sig for c, (_, sig) in nominal.items()}, out.parent)
    print(
        f"study {config.name}: nominal run, {config.time.horizon:g} s, "
        f"dt = {config.time.control_dt:g} s, {config.time.substeps} RK4 substeps"
    )
    print(format_metrics_table({c: m for c, (m, _) in nominal.items()}))
    print(f"wrote {out}")
    for f in figs:
        print(f"wrote {f}")
    return 0
