"""Run every scenario study (``studies/scenario_*.toml``) and tabulate them: scenario ×
controller -> median and p95 pos_rms, and the I-PD's paired win rate.

    python studies/scenarios.py [--n-samples N]

Each study is run through the public API into ``results/scenarios/<name>/`` (a finished one is
kept, so a killed run resumes). The table goes to stdout and, with every summary, to
``results/scenarios/summary.json`` and ``results/scenarios/summary.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import ductjax

OUT = Path("results/scenarios")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-samples", type=int, help="override each study's n_samples")
    args = ap.parse_args()
    ductjax.configure()  # float64 and one CPU device per core, before any JAX operation

    rows = []
    for study in sorted(Path(__file__).parent.glob("scenario_*.toml")):
        config = ductjax.load_study(study)
        if args.n_samples:
            config = dataclasses.replace(
                config, study=dataclasses.replace(config.study, n_samples=args.n_samples)
            )
        out = OUT / config.name / f"{config.name}.h5"
        if not out.exists():
            ductjax.run_study(config, out=out)
        r = ductjax.open_results(out)
        row = {
            "scenario": config.name.removeprefix("scenario_"),
            "path": config.reference_kind,
            "n_samples": int(r.attrs["n_samples"]),
            # the second controller (the I-PD) against the baseline, the first
            "win_rate": r.paired.get(r.controllers[1], {})
            .get("pos_rms", {})
            .get("win_rate", float("nan")),
        }
        for c, ms in r.summary.items():
            s = ms["pos_rms"]
            row[c] = {
                "p50": s["p50"],
                "p95": s["p95"],
                "mean": s["mean"],
                "ci95": [s["ci95_lo"], s["ci95_hi"]],
                "n_ok": s["n_ok"],
            }
        rows.append(row)

    lines = [
        "| scenario | path | n | backstepping p50 / p95 [mm] | "
        "backstepping + I-PD p50 / p95 [mm] | I-PD lower |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        cells = []
        for c in ("backstepping", "backstepping_ipd"):
            s = row.get(c)
            cells.append(f"{1e3 * s['p50']:.1f} / {1e3 * s['p95']:.1f}" if s else "–")
        lines.append(
            f"| {row['scenario']} | {row['path']} | {row['n_samples']} | "
            f"{cells[0]} | {cells[1]} | {100 * row['win_rate']:.1f}% |"
        )
    table = "\n".join(lines)
    print(table)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "summary.json").write_text(json.dumps(rows, indent=2))
    (OUT / "summary.md").write_text(table + "\n")
    print(f"wrote {OUT / 'summary.json'} and {OUT / 'summary.md'}")


if __name__ == "__main__":
    main()
