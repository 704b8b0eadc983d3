"""The probability that a sample fails the study's
``[requirements]``, estimated by subset simulation (Au & Beck 2001), for probabilities far
below what plain Monte Carlo resolves (docs/model.md, "Rare failures").

The estimator (:func:`subset_simulation`) works on any vectorised limit-state function
g(z, key) of standard-normal coordinates z [n, d] and an integer disturbance key [n]; a sample
fails where g > 0. For a study, z are the uncertain parameters mapped to standard-normal
space (:func:`to_physical`), the key picks the brush-disturbance sequence, and
g = max over the requirements of metric / limit − 1 (+inf where the status is not ok), the
relative margin of :func:`ductjax.engine.verdicts.margins`. Every step of a level's Markov chains is
one batched call of the forward engine (:func:`ductjax.engine.montecarlo.evaluate`).

This module computes and returns plain data; the command (``ductjax.commands.rare``) writes
``/rare`` into the file :func:`ductjax.store.target_file` chooses (docs/results-format.md,
"/rare").
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import special as _sp

from ductjax.base.progress import Progress, silent
from ductjax.model.config import StudyConfig

if TYPE_CHECKING:
    from ductjax.store.journal import Journal

__all__ = [
    "KEY_BASE",
    "SubsetResult",
    "subset_simulation",
    "lognormal_interval",
    "to_physical",
    "to_standard",
    "study_limit_state",
    "rare_tree",
    "format_rare",
]

#: Disturbance keys of the chains are those of Monte Carlo sample indices KEY_BASE + c, c a
#: counter: disjoint from any study's own samples (n_samples < 2^31), so the subset
#: simulation's disturbances are fresh draws, independent of the study's.
KEY_BASE = 2**31

LimitState = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclasses.dataclass
class SubsetResult:
    """What :func:`subset_simulation` found.

    Attributes:
        p_fail: the estimate of P(g > 0).
        cov: its coefficient of variation, Au & Beck's estimator (with the chains'
            correlation), levels taken as independent.
        thresholds: [m] the intermediate thresholds b_1 < b_2 < ... (a level stops at b >= 0,
            or continues below ``curve_down_to``).
        level_p: [m + 1] the conditional probability of each level (p0, ..., p0, P_last).
        level_cov: [m + 1] the c.o.v. of each level's conditional probability.
        level_gamma: [m + 1] the chain-correlation factor gamma_j (0 at level 0).
        n_levels: levels run (Monte Carlo level included).
        n_simulations: limit-state evaluations in all.
        n_simulations_p_fail: those up to the level that fixed ``p_fail``.
        converged: a threshold reached 0 (else ``p_fail`` is an estimate of the probability
            of the last level's event, an upper bound, and max_levels was too small).
        acceptance: [m] share of accepted chain moves per level.
        curve_x, curve_p: the estimated CCDF P(g > x) at x = every sample's g, from all levels
            (the standard subset-simulation curve), x ascending.
        fail_z: [k, d] the distinct failing samples found (g > 0), in standard-normal space.
        fail_keys: [k] their disturbance keys; fail_g: [k] their g.
    """

    p_fail: float
    cov: float
    thresholds: np.ndarray
    level_p: np.ndarray
    level_cov: np.ndarray
    level_gamma: np.ndarray
    n_levels: int
    n_simulations: int
    n_simulations_p_fail: int
    converged: bool
    acceptance: np.ndarray
    curve_x: np.ndarray
    curve_p: np.ndarray
    fail_z: np.ndarray
    fail_keys: np.ndarray
    fail_g: np.ndarray


def _gamma(ind: np.ndarray) -> float:
    """Au & Beck's chain-correlation factor gamma = 2 sum_{k=1}^{Ns-1} (1 − k/Ns) rho(k) of
    the indicators ``ind`` [Ns, Nc] (chain step, chain), with rho(k) the estimated lag-k
    correlation of the indicator, pooled over the Nc chains (Au & Beck 2001, eqs. 25-29)."""
    ns, nc = ind.shape
    x = ind.astype(np.float64)
    p = x.mean()
    r0 = p * (1.0 - p)
    if r0 <= 0.0:
        return 0.0
    g = 0.0
    for k in range(1, ns):
        rk = (x[:-k] * x[k:]).sum() / (nc * (ns - k)) - p * p
        g += 2.0 * (1.0 - k / ns) * rk / r0
    return float(g)


def lognormal_interval(p: float, cov: float, confidence: float) -> tuple[float, float]:
    """The interval of a positive estimate with coefficient of variation ``cov``, taking
    log p̂ as normal with variance ln(1 + cov²): p̂ · exp(∓ z σ). It stays positive, and is
    wider above than below, as the skewed sampling distribution of a product of level
    probabilities is (docs/model.md, "Rare failures")."""
    if not p > 0 or not math.isfinite(cov):
        return 0.0, 1.0 if not p > 0 else math.inf
    s = math.sqrt(math.log1p(cov * cov))
    z = float(_sp.ndtri(0.5 + confidence / 2.0))
    return p * math.exp(-z * s), min(1.0, p * math.exp(z * s))


def subset_simulation(
    limit_state: LimitState,
    dim: int,
    *,
    p0: float = 0.1,
    n_per_level: int = 1000,
    max_levels: int = 10,
    seed: int = 0,
    spread: float = 1.0,
    key_redraw: float = 0.5,
    curve_down_to: float = 1.0,
    on_level: Callable[[int, float, int], None] | None = None,
    journal: Journal | None = None,
    journal_unit: str = "level",
) -> SubsetResult:
    """Estimate P(g(Z, K) > 0) for Z ~ N(0, I_dim) and an independent disturbance key K.

    Level 0 is plain Monte Carlo of ``n_per_level`` samples. The threshold of each level is
    the (1 − p0) sample quantile of g, so P(g > b_j | g > b_{j−1}) = p0; its N·p0 largest
    samples seed as many Markov chains of 1/p0 states each, which make the next level's
    samples, conditional on g > b_j. The levels stop when a threshold reaches 0; then
    p_fail = p0^m · (share of the last level with g > 0).

    The chain kernel is the modified Metropolis algorithm (component-wise, Au & Beck 2001):
    each coordinate proposes z_k + spread·N(0, 1) and keeps it with probability
    min(1, φ(ξ_k)/φ(z_k)); independently, with probability ``key_redraw``, the candidate
    gets a fresh disturbance key drawn from its prior. The joint candidate is accepted if its
    g exceeds the level's threshold, and the chain stays put otherwise. Each block's proposal
    is reversible with respect to its prior (the key redraw is an independence proposal from
    the prior, whose Metropolis ratio is 1), so the kernel leaves the prior conditioned on
    the level's event invariant. ``key_redraw = 0`` keeps each chain's key: see
    docs/model.md, "Rare failures", for what that estimates.

    Args:
        limit_state: g(z [n, dim] float64, keys [n] int64) -> [n] float64; +inf is allowed
            (a failed run). Called once per level step with n = n_per_level (level 0) or
            n = n_per_level·p0 (each chain step).
        dim: number of standard-normal coordinates.
        p0: conditional probability of a level; 1/p0 and n_per_level·p0 must be integers.
        n_per_level: samples per level N.
        max_levels: the most levels, Monte Carlo level included.
        seed: of the numpy generator of the proposals and of level 0.
        spread: standard deviation of the component-wise proposal.
        key_redraw: probability that a move redraws the disturbance key.
        curve_down_to: keep adding levels past the failure threshold until the level
            probability p0^j is below this (for the CCDF curve only; 1 adds none).
        on_level: called after each level with (level, threshold, n_simulations so far).
        journal: if given, each level's samples are committed to it as
            ``<journal_unit>_<level>`` (with the generator's state and the key counter after
            them), and a level committed already is read back instead of run: a rerun
            continues after the last committed level, bitwise as if never stopped.

    Returns:
        A :class:`SubsetResult`. Keys are 0, 1, 2, ... in the order they are drawn.
    """
    nc = int(round(n_per_level * p0))
    ns = int(round(1.0 / p0))
    if nc < 1 or abs(nc - n_per_level * p0) > 1e-9 or abs(ns - 1.0 / p0) > 1e-9:
        raise ValueError("1/p0 and n_per_level * p0 must be positive integers")
    rng = np.random.default_rng(seed)
    next_key = 0

    def fresh(n: int) -> np.ndarray:
        nonlocal next_key
        k = np.arange(next_key, next_key + n, dtype=np.int64)
        next_key += n
        return k

    def load(level: int) -> dict[str, Any] | None:
        """Level ``level``'s committed unit, the generator and the key counter set as after
        it; None if it is not committed."""
        nonlocal next_key
        unit = None if journal is None else journal.load(f"{journal_unit}_{level:03d}")
        if unit is not None:
            rng.bit_generator.state = json.loads(unit["attrs"]["rng_state"])
            next_key = int(unit["attrs"]["next_key"])
        return unit

    def commit(level: int, tree: dict[str, Any]) -> dict[str, Any]:
        """``tree`` (level ``level``'s samples and counts) with the generator's state and the
        key counter after it, committed to ``journal`` as one unit."""
        if journal is not None:
            state = json.dumps(rng.bit_generator.state)  # its 128-bit integers exactly
            tree["attrs"] |= {"rng_state": state, "next_key": next_key}
            journal.save(f"{journal_unit}_{level:03d}", tree)
        return tree

    # A level is either run and committed, or read back from its unit: the rest (thresholds,
    # seeds, the callbacks) is recomputed from the samples, so a rerun replays it exactly.
    unit = load(0)
    if unit is None:
        z = rng.standard_normal((n_per_level, dim))
        keys = fresh(n_per_level)
        g = np.asarray(limit_state(z, keys), np.float64)
        unit = commit(0, {"z": z, "keys": keys, "g": g, "attrs": {"n_sim": n_per_level}})
    z, keys, g, n_sim = unit["z"], unit["keys"], unit["g"], int(unit["attrs"]["n_sim"])
    # every sample of every level, with the level it belongs to, for the curve and failures
    seen_z, seen_k, seen_g = [z], [keys], [g]
    levels_g = [g]  # the samples of each level, level order
    thresholds, acceptance = [], []
    stop_level, n_sim_p, converged = None, n_sim, False
    level_ps, cum_p = [], 1.0  # P_j of the intermediate levels, and their product
    for level in range(1, max_levels + 1):
        # The threshold lies between the (N − Nc)-th and the next larger *distinct* value
        # (Au & Beck take the midpoint of the order statistics). Chains that stayed put
        # repeat a state, and a tie across the cut would put a seed that fails "g > b" into
        # the next level, biasing it upwards (measured: +15% at P = 1e-3 when chains stick).
        # With a tie the level keeps fewer seeds, P_j = n_seeds / N, and the Nc chains start
        # from them in turn.
        below = np.sort(g)[-nc - 1]
        above = g > below
        n_seed = int(above.sum())
        b = 0.5 * (below + g[above].min()) if n_seed else below
        if stop_level is None and b >= 0.0:
            stop_level, n_sim_p, converged = level - 1, n_sim, True
        if on_level is not None:
            on_level(level - 1, float(b), n_sim)
        if stop_level is not None and cum_p <= curve_down_to:
            break
        if level == max_levels or not math.isfinite(b) or n_seed == 0:
            break
        thresholds.append(float(b))
        level_ps.append(n_seed / n_per_level)
        cum_p *= n_seed / n_per_level
        unit = load(level)
        if unit is None:
            ids = np.flatnonzero(above)
            seeds = ids[np.argsort(g[ids], kind="stable")][np.arange(nc) % n_seed]
            cz, ck, cg = z[seeds].copy(), keys[seeds].copy(), g[seeds].copy()
            zs, ks, gs = [cz.copy()], [ck.copy()], [cg.copy()]
            cands_z, cands_k, cands_g = [], [], []
            acc = 0
            for _ in range(ns - 1):
                xi = cz + spread * rng.standard_normal(cz.shape)
                keep = rng.random(cz.shape) < np.exp(0.5 * (cz * cz - xi * xi))
                redraw = rng.random(nc) < key_redraw
                # one joint candidate: the z move and (with probability key_redraw) a new
                # key. Measured on a linear g that ignores the key, making them alternative
                # moves instead doubled the chain correlation (gamma 1.5 -> 3.5 per level).
                cand = np.where(keep, xi, cz)
                cand_k = ck.copy()
                cand_k[redraw] = fresh(int(redraw.sum()))
                cand_g = np.asarray(limit_state(cand, cand_k), np.float64)
                n_sim += nc
                ok = cand_g > b
                acc += int(ok.sum())
                cz, ck, cg = (
                    np.where(ok[:, None], cand, cz),
                    np.where(ok, cand_k, ck),
                    np.where(ok, cand_g, cg),
                )
                cands_z.append(cand), cands_k.append(cand_k), cands_g.append(cand_g)
                zs.append(cz.copy()), ks.append(ck.copy()), gs.append(cg.copy())
            level_tree = {
                "z": np.concatenate(zs),  # [Ns * Nc, dim], chain step major
                "keys": np.concatenate(ks),
                "g": np.concatenate(gs),
                "cand_z": np.concatenate(cands_z),  # every candidate, in the order drawn
                "cand_keys": np.concatenate(cands_k),
                "cand_g": np.concatenate(cands_g),
                "attrs": {"n_sim": n_sim, "acceptance": acc / (nc * (ns - 1)), "threshold": b},
            }
            unit = commit(level, level_tree)
        z, keys, g, n_sim = unit["z"], unit["keys"], unit["g"], int(unit["attrs"]["n_sim"])
        seen_z.append(unit["cand_z"]), seen_k.append(unit["cand_keys"])
        seen_g.append(unit["cand_g"])
        acceptance.append(float(unit["attrs"]["acceptance"]))
        levels_g.append(g)
    if stop_level is None:  # max_levels reached below the failure threshold
        stop_level, n_sim_p = len(levels_g) - 1, n_sim

    m = stop_level  # p_fail is read at level m, whose lower threshold is b_m (< 0)
    thr = np.array(thresholds)
    level_p = np.array(level_ps[:m] + [float(np.mean(levels_g[m] > 0.0))])
    cov2, covs, gammas = 0.0, [], []
    for j, p in enumerate(level_p):
        bj = 0.0 if j == m else thr[j]
        lg = levels_g[j]
        gam = 0.0 if j == 0 else _gamma((lg > bj).reshape(ns, nc))
        c2 = (1.0 - p) / (n_per_level * p) * (1.0 + gam) if p > 0 else math.inf
        covs.append(math.sqrt(c2)), gammas.append(gam)
        cov2 += c2
    p_fail = float(np.prod(level_p))

    # The CCDF: level j's samples give P(g > x) = p0^j · (share above x) for x between its
    # lower threshold b_j and the next one (docs/model.md, "Rare failures").
    xs, ps = [], []
    lows = [-np.inf] + list(thr)
    for j, lg in enumerate(levels_g):
        hi = thr[j] if j < len(thr) else np.inf
        srt = np.sort(lg)
        frac = 1.0 - np.arange(1, len(srt) + 1) / len(srt)  # share strictly above srt[i]
        sel = (srt >= lows[j]) & (srt < hi) & np.isfinite(srt)
        xs.append(srt[sel]), ps.append(np.prod(level_ps[:j]) * frac[sel])
    cx, cp = np.concatenate(xs), np.concatenate(ps)
    o = np.argsort(cx, kind="stable")

    allz, allk, allg = np.concatenate(seen_z), np.concatenate(seen_k), np.concatenate(seen_g)
    bad = allg > 0.0
    _, first = np.unique(np.column_stack([allz[bad], allk[bad]]), axis=0, return_index=True)
    sel = np.flatnonzero(bad)[np.sort(first)]
    return SubsetResult(
        p_fail=p_fail,
        cov=math.sqrt(cov2) if p_fail > 0 else math.inf,
        thresholds=thr,
        level_p=level_p,
        level_cov=np.array(covs),
        level_gamma=np.array(gammas),
        n_levels=len(levels_g),
        n_simulations=int(n_sim),
        n_simulations_p_fail=int(n_sim_p),
        converged=converged,
        acceptance=np.array(acceptance),
        curve_x=cx[o],
        curve_p=cp[o],
        fail_z=allz[sel],
        fail_keys=allk[sel],
        fail_g=allg[sel],
    )


# ----------------------------------------------------------------------------------------
# The study's limit state


def to_physical(config: StudyConfig, z: np.ndarray) -> dict[str, np.ndarray]:
    """The isoprobabilistic map of standard-normal coordinates z [n, d] (d = the study's
    uncertain parameters, in the order of ``config.uncertainty``) to plant values, each
    parameter's :meth:`ductjax.model.distributions.Distribution.from_standard`: uniform (lo, hi)
    -> lo + (hi − lo) Φ(z); normal (mean, std) -> mean + std z; truncated normal
    -> its inverse CDF of Φ(z).

    Returns:
        parameter name -> float64 [n].
    """
    z = np.asarray(z, np.float64)
    return {u.name: u.dist.from_standard(z[:, j]) for j, u in enumerate(config.uncertainty)}


def to_standard(config: StudyConfig, draws: dict[str, np.ndarray]) -> np.ndarray:
    """The inverse of :func:`to_physical`: plant values -> z [n, d]."""
    return np.column_stack(
        [u.dist.to_standard(np.asarray(draws[u.name], np.float64)) for u in config.uncertainty]
    )


def study_limit_state(config: StudyConfig, controller: str) -> LimitState:
    """g(z, key) of one controller: the relative requirement margin
    max_r metric_r / limit_r − 1 over the limits and -rho over the formulas (+inf for a run
    whose status is not ok), of the plant
    :func:`to_physical` (z) and the disturbance of Monte Carlo sample index KEY_BASE + key.

    Each call is one batched engine call (:func:`ductjax.engine.montecarlo.evaluate`), padded to
    ``n_per_level · p0`` samples so that every chain step runs the same compiled program."""
    from ductjax.engine import montecarlo as mc
    from ductjax.engine.verdicts import ALL, margins
    from ductjax.model.metrics import METRIC_NAMES
    from ductjax.model.signals import RHO_PREFIX

    limits, formulas = config.requirements.limits, config.requirements.formulas
    pad = int(round(config.rare.n_per_level * config.rare.p0))
    engine = mc.prepare(config)  # once per limit state, not per chain step

    def g(z: np.ndarray, keys: np.ndarray) -> np.ndarray:
        idx = (KEY_BASE + np.asarray(keys, np.int64)).astype(np.uint32)
        _, dist_keys = mc.sample_keys(engine.study.seed, idx)
        m, _, *rho = mc.evaluate(
            engine,
            controller,
            to_physical(config, z),
            disturbance_keys=dist_keys,
            pad_to=pad,
            observe=_nothing,
            monitors=engine.monitors,
        )
        metrics = dict(zip(METRIC_NAMES, m))
        for i, (name, _) in enumerate(formulas):  # a formula's g is -rho (docs/model.md §16)
            metrics[RHO_PREFIX + name] = rho[0][:, i]
        return margins(metrics, limits, formulas)[ALL]

    return g


def _nothing(signals: Any) -> tuple[()]:
    return ()


def rare_tree(
    config: StudyConfig, results: dict[str, SubsetResult], seconds: dict[str, float]
) -> dict[str, Any]:
    """The ``/rare`` group for ``store.write_group`` (docs/results-format.md, "/rare")."""
    r = config.rare
    conf = config.requirements.confidence
    names = [u.name for u in config.uncertainty]
    tree: dict[str, Any] = {
        "attrs": {
            "method": "subset simulation (Au & Beck 2001), modified Metropolis",
            "controllers": list(results),
            "requirements": list(config.requirements.names),
            "limits": [v for _, v in config.requirements.limits],
            "limit_state": "g = max over requirements of metric / limit - 1"
            + (" (-rho for a formula)" if config.requirements.formulas else "")
            + "; fails where g > 0",
            "confidence": float(conf),
            "interval": "lognormal: log p_fail normal with variance ln(1 + cov^2)",
            "p0": float(r.p0),
            "n_per_level": int(r.n_per_level),
            "max_levels": int(r.max_levels),
            "seed": int(r.seed),
            "spread": float(r.spread),
            "key_redraw": float(r.key_redraw),
            "parameters": names,
        }
    }
    for c, s in results.items():
        lo, hi = lognormal_interval(s.p_fail, s.cov, conf)
        if not s.converged and len(s.level_p) > 1:
            # Below the limit after max_levels: failing implies g > b_last, so P(fail) is at
            # most the last level's probability; its interval's top bounds it (lo stays 0)
            ev = float(np.prod(s.level_p[:-1]))
            lo, hi = (
                0.0,
                lognormal_interval(ev, float(np.sqrt(np.sum(s.level_cov[:-1] ** 2))), conf)[1],
            )
        fz = s.fail_z.reshape(-1, len(names))
        tree[c] = {
            "attrs": {
                "p_fail": float(s.p_fail),
                "cov": float(s.cov),
                "p_fail_lo": float(lo),
                "p_fail_hi": float(hi),
                "n_simulations": int(s.n_simulations),
                "n_simulations_p_fail": int(s.n_simulations_p_fail),
                "n_levels": int(s.n_levels),
                "converged": bool(s.converged),
                "n_failing": int(len(s.fail_g)),
                "wall_time_s": float(seconds[c]),
            },
            "thresholds": s.thresholds,
            "level_p": s.level_p,
            "level_cov": s.level_cov,
            "level_gamma": s.level_gamma,
            "acceptance": s.acceptance,
            "curve_g": s.curve_x,
            "curve_p": s.curve_p,
            "failing_z": fz,
            "failing_g": s.fail_g,
            "failing_keys": (KEY_BASE + s.fail_keys).astype(np.int64),
            "failing_params": {k: v for k, v in to_physical(config, fz).items()}
            if len(fz)
            else {n: np.zeros(0) for n in names},
        }
    return tree


def _not_converged_note(s: dict[str, Any], max_levels: int) -> str:
    """Why a controller's levels stopped below the limit: at ``max_levels``, or earlier
    because a level's Nc + 1 largest g tie (chains stuck on a plateau of g, e.g. a metric that
    saturates), so that its threshold cannot move up and the chains never reach g > 0."""
    bound = f"P(fail) <= {s['p_fail_hi']:.3g}, the last level's probability"
    if int(s["n_levels"]) >= max_levels:
        return (
            f"  (max_levels reached below the limit: {bound}; raise [rare] max_levels to "
            "resolve it)"
        )
    return (
        f"  (the levels stopped moving after {int(s['n_levels'])} of at most {max_levels}: "
        "the largest g of the last level tie, so its threshold cannot rise and the failure "
        f"region g > 0 was not reached; {bound}; more levels would not help)"
    )


def format_rare(tree: dict[str, Any]) -> str:
    """One line per controller: p_fail [interval], cov, simulations, levels."""
    a = tree["attrs"]
    conf = float(a["confidence"])
    lines = [
        f"subset simulation, p0 = {a['p0']:g}, {int(a['n_per_level'])} samples per level; "
        f"p_fail of all requirements [{100 * conf:g}% interval, lognormal on the c.o.v.]"
    ]
    for c in a["controllers"]:
        s = tree[str(c)]["attrs"]
        note = "" if s["converged"] else _not_converged_note(s, int(a["max_levels"]))
        lines.append(
            f"  {str(c):18s} p_fail = {s['p_fail']:.3g} [{s['p_fail_lo']:.3g}, "
            f"{s['p_fail_hi']:.3g}], cov {s['cov']:.2f}, {int(s['n_levels'])} levels, "
            f"{int(s['n_simulations'])} simulations, {int(s['n_failing'])} failing "
            f"samples found{note}"
        )
    return "\n".join(lines)


def run_rare(
    config: StudyConfig,
    controller: str,
    progress: Progress | None = None,
    *,
    journal: Journal | None = None,
) -> tuple[SubsetResult, float]:
    """Subset simulation of one controller of the study; (result, wall seconds, this call's).

    ``progress`` (silent if None) shows the phase ``<controller>: levels``, one step per
    level, with its threshold and the simulations so far. With ``journal`` each level is
    committed to it (``<controller>_level_<j>``) and read back by a rerun, bitwise."""
    r = config.rare
    p = silent(progress)
    # No total: the levels end where the thresholds reach the failure region, which is what
    # is being estimated; max_levels is only a cap (a total of 10^9 showed an ETA of 10^9 s).
    p.phase(f"{controller}: levels (at most {r.max_levels})", None, "level")

    def show(level: int, b: float, n: int) -> None:
        p.update(threshold_g=b, simulations=n)

    t0 = time.perf_counter()
    res = subset_simulation(
        study_limit_state(config, controller),
        len(config.uncertainty),
        p0=r.p0,
        n_per_level=r.n_per_level,
        max_levels=r.max_levels,
        seed=r.seed,
        spread=r.spread,
        key_redraw=r.key_redraw,
        curve_down_to=r.curve_down_to,
        on_level=show,
        journal=journal,
        journal_unit=f"{controller}_level",
    )
    p.end()
    return res, time.perf_counter() - t0
