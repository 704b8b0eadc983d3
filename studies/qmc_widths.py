"""Interval widths of mean and p95 pos_rms (backstepping + I-PD), random against Sobol
sampling, at n = 256, 512, ~1000 and ~8000: random from `ductjax run
studies/paper_mc_10k.toml` (its first 1000 samples are paper_mc's, sample i's draws depending
only on the seed and i; `results/paper_mc/paper_mc.h5` stands in below n = 1000 when the 10k
file is absent), Sobol from `ductjax run studies/paper_mc_sobol.toml` (docs/model.md,
"Quasi-Monte Carlo"). Random: the
bootstrap CI the summary reports, and the same Student-t over 8 groups (i mod 8) that Sobol
uses; Sobol: Student-t over its 8 scrambles. Run from the repository root."""

from pathlib import Path

import numpy as np

from ductjax.engine.qmc import replicate_interval
from ductjax.store import open_results

_10K = Path("results/paper_mc_10k/paper_mc_10k.h5")
rnd = open_results(_10K if _10K.exists() else "results/paper_mc/paper_mc.h5").metrics[
    "backstepping_ipd"
]
sob = open_results("results/paper_mc_sobol/paper_mc_sobol.h5").metrics["backstepping_ipd"]


def p95(v):
    return np.quantile(v, 0.95)


rng = np.random.default_rng(0)


def boot(v, stat, B=2000):
    s = [stat(v[rng.integers(0, len(v), len(v))]) for _ in range(B)]
    lo, hi = np.quantile(s, [0.025, 0.975])
    return hi - lo


print(
    "n | random mean: bootstrap / 8-group t | sobol mean (8 scrambles) | ratio (t/t) | random p95: bootstrap / 8-group t | sobol p95 | ratio"
)
sizes = [(256, 256), (512, 512), (1000, 1024), (8000, 8192)]
for n_r, n_s in [(a, b) for a, b in sizes if a <= len(rnd["pos_rms"]) and b <= len(sob["pos_rms"])]:
    vr, vs = rnd["pos_rms"][:n_r], sob["pos_rms"][:n_s]
    okr, oks = rnd["status"][:n_r] == 0, sob["status"][:n_s] == 0
    wr = [boot(vr[okr], np.mean), np.ptp(replicate_interval(vr, okr, 8, stat=np.mean)[1:])]
    ws = np.ptp(replicate_interval(vs, oks, 8, stat=np.mean)[1:])
    pr = [boot(vr[okr], p95), np.ptp(replicate_interval(vr, okr, 8, stat=p95)[1:])]
    ps = np.ptp(replicate_interval(vs, oks, 8, stat=p95)[1:])
    print(
        f"{n_r}/{n_s} | {wr[0] * 1e3:.3f} / {wr[1] * 1e3:.3f} mm | {ws * 1e3:.3f} mm | {ws / wr[1]:.2f} (vs bootstrap {ws / wr[0]:.2f}) | {pr[0] * 1e3:.2f} / {pr[1] * 1e3:.2f} mm | {ps * 1e3:.2f} mm | {ps / pr[1]:.2f} (vs bootstrap {ps / pr[0]:.2f})"
    )
print("means", rnd["pos_rms"].mean(), sob["pos_rms"].mean())
