"""The worst plant in the study's uncertainty box, found with gradients (``ductjax worst-case``),
and how far the box can grow before the worst case breaks a requirement (``ductjax margin``).

Notation (docs/model.md, "Worst case and margins"): the d uncertain parameters x (the
``[uncertainty]`` entries) range over the support box [lo, hi]: a uniform parameter's
interval, mean +- ``[worst_case] sigma_box`` std of a normal one. The search runs on the
box-normalised coordinates u = (x - lo) / (hi - lo) in [0, 1]^d.

The brush disturbance is random, so the objective fixes it: R = ``[worst_case]
n_disturbances`` disturbance keys from the named stream :data:`WORST_CASE_STREAM` of the study
seed, the same for every candidate plant and for every controller. The objective of a plant x
is the worst of the R runs,

    f(x) = max_r m(x, d_r)            m = the metric, e.g. pos_max [m]

the max, not the mean, because a requirement holds per run: a plant fails when any brush
sequence makes it fail, and the Monte Carlo maximum it is compared with is a max over
(plant, brush) pairs too.

The search is projected gradient ascent: Adam (optax) on u, clipped to [0, 1]^d after each
step, from ``n_starts`` starts (the file's worst Monte Carlo samples of that controller, then
random points of the box). f is a max over time (pos_max) and over r: it is differentiable
almost everywhere and its gradient is that of the active run at its active time step, which
is the ascent direction of f itself; Adam's normalised steps do not need a smooth surrogate.
The gradient is the reverse pass of the gradient engine
(:func:`ductjax.engine.autodiff.batch_metrics`, the one ``sensitivity`` and ``tuning`` use). The reported ``value`` is the metric of the best plant re-evaluated
with the forward Monte Carlo engine (:func:`ductjax.engine.montecarlo.evaluate`), not the gradient
code.

Cost: ``n_simulations`` counts forward trajectories plus :data:`GRADIENT_COST` per
trajectory of a gradient evaluation (its measured cost in forward runs).

The margin scales the box about the nominal plant x0 (the study's ``[platform]``/``[brush]``
value of a uniform parameter, clipped into its interval; the mean of a normal one):
box(alpha) = [x0 + alpha (lo - x0), x0 + alpha (hi - x0)]. It bisects alpha in [0, 1] with a
cheaper worst-case search inside (``margin_starts``, ``margin_steps``), until
alpha_hi - alpha_lo <= :data:`ALPHA_TOL`.
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ductjax.base.progress import Progress, silent
from ductjax.engine import autodiff as ad
from ductjax.engine import montecarlo as mc
from ductjax.model.config import StudyConfig
from ductjax.model.metrics import STATUS_OK
from ductjax.store.journal import Journal

__all__ = [
    "WORST_CASE_STREAM",
    "GRADIENT_COST",
    "ALPHA_TOL",
    "Box",
    "WorstCase",
    "Margin",
    "support_box",
    "disturbance_keys",
    "requirement_limits",
    "formula_index",
    "sign_of",
    "sample_objective",
    "worst_values",
    "sample_values",
    "forward_values",
    "objective_and_grad",
    "search",
    "mc_starts",
    "worst_case",
    "margin",
    "influence_ranking",
    "worst_case_signals",
    "worst_case_tree",
    "run_worst_case",
    "unit_name",
]

#: fold_in index of the study seed reserved for the worst-case disturbance keys and random
#: starts (the Monte Carlo samples use 0..n-1, the nominal run 2^32 - 1).
WORST_CASE_STREAM = 2**32 - 2

#: Forward runs one gradient trajectory costs: the checkpointed reverse pass against the
#: forward pass of the same batch, 4.3x at the paper's 60 s horizon on one pinned core (the
#: measurements in docs/performance.md; 3.5x at 10 s). Process CPU time on a 2-core
#: machine loaded ~10 deep gave 6.3x (backstepping) and 5.8x (I-PD) at 10 s, 32 runs: a
#: loaded box penalises the memory-heavy reverse pass more (docs/model.md, "Worst case and
#: margins").
GRADIENT_COST = 4.3

#: The margin bisection stops when alpha_hi - alpha_lo <= ALPHA_TOL.
ALPHA_TOL = 0.01


# ----------------------------------------------------------------------------------------
# The box


@dataclasses.dataclass(frozen=True)
class Box:
    """The support box of the uncertain parameters ``names`` [d]: ``lo``, ``hi``, ``nominal``
    are float64 [d] in the parameters' own units."""

    names: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray
    nominal: np.ndarray

    def scaled(self, alpha: float) -> Box:
        """The box scaled about the nominal plant by ``alpha`` (1: this box, 0: the point)."""
        return Box(
            self.names,
            self.nominal + alpha * (self.lo - self.nominal),
            self.nominal + alpha * (self.hi - self.nominal),
            self.nominal,
        )

    def only(self, name: str) -> Box:
        """Only ``name`` uncertain: every other parameter pinned at its nominal value."""
        keep = np.array([n == name for n in self.names])
        return Box(
            self.names,
            np.where(keep, self.lo, self.nominal),
            np.where(keep, self.hi, self.nominal),
            self.nominal,
        )

    def to_x(self, u: np.ndarray) -> np.ndarray:
        """Plant values [..., d] of box coordinates u [..., d] in [0, 1]."""
        return self.lo + (self.hi - self.lo) * u

    def to_u(self, x: np.ndarray) -> np.ndarray:
        """Box coordinates of plant values x [..., d], clipped into [0, 1] (0 on a flat axis)."""
        width = self.hi - self.lo
        u = np.divide(
            x - self.lo, width, out=np.zeros(np.broadcast(x, width).shape), where=width > 0
        )
        return np.clip(u, 0.0, 1.0)

    def faces(self, x: np.ndarray, tol: float = 1e-6) -> dict[str, str]:
        """Which face of the box the plant x [d] sits on: name -> "lo" or "hi" (within
        ``tol`` of the width; flat axes are left out)."""
        out = {}
        for j, n in enumerate(self.names):
            w = self.hi[j] - self.lo[j]
            if w <= 0:
                continue
            if x[j] - self.lo[j] <= tol * w:
                out[n] = "lo"
            elif self.hi[j] - x[j] <= tol * w:
                out[n] = "hi"
        return out


def support_box(config: StudyConfig) -> Box:
    """The study's support box, each parameter's
    :meth:`ductjax.model.distributions.Distribution.box`: [lo, hi] of a uniform parameter,
    mean +- sigma_box std of a normal one (cut to [lo, hi] for a truncated normal); nominal =
    its :meth:`~ductjax.model.distributions.Distribution.nominal` (a uniform's: the study's plant
    value), clipped into the box."""
    k = config.worst_case.sigma_box
    names, lo, hi, nom = [], [], [], []
    for u in config.uncertainty:
        a, b = u.dist.box(k)
        x0 = min(max(u.dist.nominal(float(getattr(config.plant, u.name))), a), b)
        names.append(u.name)
        lo.append(a)
        hi.append(b)
        nom.append(x0)
    return Box(tuple(names), np.array(lo, float), np.array(hi, float), np.array(nom, float))


def _stream(seed: int) -> tuple[Any, Any]:
    """(disturbance root, random-start key) of the worst-case stream of ``seed``."""
    root = jax.random.fold_in(jax.random.key(seed), WORST_CASE_STREAM)
    dist_root, start_key = jax.random.split(root)
    return dist_root, start_key


def disturbance_keys(config: StudyConfig) -> Any:
    """The R shared disturbance keys [R]: draw r is ``fold_in(dist_root, r)``."""
    dist_root, _ = _stream(config.study.seed)
    r = jnp.arange(config.worst_case.n_disturbances, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(dist_root, i))(r)


def random_starts(config: StudyConfig, n: int, d: int) -> np.ndarray:
    """n uniform random points of [0, 1]^d, from the worst-case stream (float64 [n, d])."""
    _, key = _stream(config.study.seed)
    return np.asarray(jax.random.uniform(key, (n, d), jnp.float64))


def requirement_limits(config: StudyConfig) -> dict[str, float]:
    """metric -> limit of the study's ``[requirements]`` (empty when it has none). Read
    through ``getattr`` so that a config without requirements works too; confidence and
    target_p_fail are settings, not metrics."""
    from ductjax.model.metrics import METRIC_NAMES

    req = getattr(config, "requirements", None)
    if req is None:
        return {}
    limits = getattr(req, "limits", req)
    if dataclasses.is_dataclass(limits) and not isinstance(limits, type):
        limits = dataclasses.asdict(limits)
    if hasattr(limits, "items"):
        pairs = list(limits.items())
    else:  # a sequence of (metric, limit) pairs or of objects with .metric and .limit
        pairs = [
            (getattr(x, "metric", None), getattr(x, "limit", None))
            if not isinstance(x, (tuple, list))
            else tuple(x)
            for x in limits
        ]
    return {k: float(v) for k, v in pairs if k in METRIC_NAMES and v is not None}


def formula_index(config: StudyConfig | mc.Prepared, name: str) -> int | None:
    """The position of the formula requirement ``name`` among the study's monitors
    (``config.monitors()``, :attr:`ductjax.engine.montecarlo.Prepared.monitors`), or None where
    ``name`` is a metric."""
    names = mc.prepare(config).formula_names
    return names.index(name) if name in names else None


def sign_of(config: StudyConfig | mc.Prepared, name: str) -> float:
    """+1 for a metric (larger is worse: the search maximises it), -1 for a formula
    requirement (smaller rho is worse: the search maximises -rho)."""
    return 1.0 if formula_index(config, name) is None else -1.0


# ----------------------------------------------------------------------------------------
# The objective: forward engine and gradient engine


def worst_values(values: Any, status: Any) -> np.ndarray:
    """``values`` (float64, any shape) with every run that is not ok (``status`` != 0:
    diverged or non-finite, docs/model.md §7) or not finite at +inf, the worst value.

    The rollout freezes a failed run's state, so its metrics are finite (or NaN) but describe
    no finished trajectory: a search that took them as they are would certify a controller
    that never finishes one.
    """
    v = np.asarray(values, float)
    ok = (np.asarray(status) == STATUS_OK) & np.isfinite(v)
    return np.where(ok, v, np.inf)


def sample_values(metrics: dict[str, np.ndarray] | None, metric: str) -> np.ndarray | None:
    """A controller's Monte Carlo ``metric`` [N] (its ``/metrics/<controller>`` group) with
    the samples that are not ok at +inf (:func:`worst_values`); None where absent."""
    if not metrics or metric not in metrics:
        return None
    v = np.asarray(metrics[metric], float)
    return worst_values(v, metrics.get("status", np.zeros(v.shape, np.int8)))


def sample_objective(
    metrics: dict[str, np.ndarray] | None, name: str, sign: float
) -> np.ndarray | None:
    """A controller's Monte Carlo samples [N] in the search's convention (larger is worse):
    the metric ``name`` (:func:`sample_values`), or for a formula requirement (``sign`` -1)
    -rho of ``metrics[RHO_PREFIX + name]`` (its ``/requirements/<controller>/<name>/rho``),
    a sample that is not ok at +inf; None where absent."""
    from ductjax.model.signals import RHO_PREFIX

    if sign > 0:
        return sample_values(metrics, name)
    key = RHO_PREFIX + name
    if not metrics or key not in metrics:
        return None
    rho = np.asarray(metrics[key], float)
    return worst_values(-rho, metrics.get("status", np.zeros(rho.shape, np.int8)))


def _draws(box: Box, x: np.ndarray, r: int) -> dict[str, np.ndarray]:
    """Plant values of candidates x [S, d], each repeated for the R draws: name -> [S R]."""
    return {n: np.repeat(x[:, j], r) for j, n in enumerate(box.names)}


def forward_values(
    config: StudyConfig, controller: str, box: Box, *, x: np.ndarray, metric: str
) -> np.ndarray:
    """The value of candidates x [S, d] with the forward Monte Carlo engine, float64 [S]: for a
    metric f, the max over the R shared disturbance draws (a run that is not ok or not
    finite counts as +inf, :func:`worst_values`); for a formula requirement ``metric``, the
    min over the draws of its exact robustness rho (a run that is not ok: -inf)."""
    keys = disturbance_keys(config)
    r = len(keys)
    engine = mc.prepare(config)
    j = formula_index(engine, metric)
    if j is not None:
        # every formula of the study in one program (one compile per controller and shape)
        m, _, rho = mc.evaluate(
            engine,
            controller,
            _draws(box, x, r),
            disturbance_keys=jnp.tile(keys, len(x)),
            pad_to=config.worst_case.n_starts * r,
            monitors=engine.monitors,
        )
        f = worst_values(-np.asarray(rho)[:, j], m.status).reshape(len(x), r)
        return -f.max(axis=1)
    m, _ = mc.evaluate(
        engine,
        controller,
        _draws(box, x, r),
        disturbance_keys=jnp.tile(keys, len(x)),
        pad_to=config.worst_case.n_starts * r,
    )  # one compiled shape
    values = worst_values(getattr(m, metric), m.status).reshape(len(x), r)
    return values.max(axis=1)


def _max_over_draws(values: Any, status: Any, theta: Any) -> Any:
    """sum_s max_r m_{s r}; ``theta`` [S, R] only carries the shape. Candidates are
    independent, so one reverse pass of the sum gives every candidate's gradient. A run
    that is not ok counts as +inf in f (:func:`objective_and_grad`); here it drops out."""
    v = values[0].reshape(theta.shape)
    # a frozen (failed or non-finite) run has no useful gradient
    ok = jnp.isfinite(v) & (status.reshape(theta.shape) == STATUS_OK)
    v = jnp.where(ok, v, 0.0)
    return jnp.sum(jnp.max(v, axis=1))


def _max_over_draws_of_formula(values: Any, status: Any, weights: Any) -> Any:
    """sum_s max_r (-rho_{s r}) of the formula that ``weights`` = (theta [S, R], pick [F])
    picks among the F formula rows of ``values``: a dynamic choice, so that one compiled
    reverse pass serves every formula of the study. ``where``, not a product with pick: a
    formula's rho may be +-inf (a boolean atom), and 0 inf is NaN."""
    theta, pick = weights
    rho = jnp.sum(jnp.where(pick[:, None], values, 0.0), axis=0)
    return _max_over_draws((-rho)[None], status, theta)


def objective_and_grad(
    config: StudyConfig, controller: str, box: Box, *, u: np.ndarray, metric: str
) -> tuple[np.ndarray, np.ndarray]:
    """f and df/du of candidates u [S, d] with the gradient engine. f is the metric, or for a
    formula requirement ``metric`` -rho (its exact robustness: min and max, whose gradient is
    that of the active sample, as for pos_max), so that the search always ascends f.

    Returns:
        (f [S] (max over the R draws), df/du [S, d] (box-normalised: df/dx times the width)).
    """
    keys = disturbance_keys(config)
    r, s = len(keys), len(u)
    # Padded (repeats of the last candidate) to margin_starts or n_starts candidates, so that
    # a study's searches run at most two compiled programs: compiling the reverse pass takes
    # minutes.
    w = config.worst_case
    size = max(s, w.margin_starts if s <= w.margin_starts else w.n_starts)
    x = box.to_x(np.concatenate([u, np.repeat(u[-1:], size - s, axis=0)]))
    draws = _draws(box, x, r)
    engine = mc.prepare(config)
    batch = ad.Batch.of_draws(engine, controller, draws, keys=jnp.tile(keys, size))
    j = formula_index(engine, metric)
    if j is None:
        out = ad.batch_metrics(
            ad.controller_params(engine, controller),
            batch,
            (metric,),
            reduce=_max_over_draws,
            weights=jnp.zeros((size, r)),
        )
        row = out.values[0]
    else:
        pick = jnp.asarray(np.arange(len(engine.monitors)) == j)
        out = ad.batch_metrics(
            ad.controller_params(engine, controller),
            batch,
            (),
            reduce=_max_over_draws_of_formula,
            weights=(jnp.zeros((size, r)), pick),
            monitors=engine.monitors,
        )
        row = -out.values[j]
    p_bar = out.grad_params
    v = worst_values(row, out.status).reshape(size, r)[:s]
    p_bar = {k: g[: s * r] for k, g in p_bar.items()}
    f = v.max(axis=1)
    g_x = np.stack([p_bar[nm].reshape(s, r).sum(axis=1) for nm in box.names], axis=1)
    return f, g_x * (box.hi - box.lo)


# ----------------------------------------------------------------------------------------
# The search


@dataclasses.dataclass(frozen=True)
class WorstCase:
    """One search's result: the worst plant found in ``box`` for ``controller``."""

    controller: str
    metric: str  # the metric, or the formula requirement's name
    box: Box
    x: np.ndarray  # [d] the worst plant
    value: float  # f(x), forward engine (a formula: its worst rho, min over the draws)
    history: np.ndarray  # [steps, starts] f (rho) per step per start, gradient engine
    best_per_start: np.ndarray  # [starts] forward f (rho) at each start's best point
    grad_u: np.ndarray  # [d] df/du at x (gradient engine), for the influence ranking
    n_disturbances: int  # R
    n_simulations: float
    seconds: float

    @property
    def params(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.box.names, self.x)}


def unit_name(*parts: str) -> str:
    """The journal unit name of ``parts`` (controller, metric, ...), joined with ".": a
    character a unit name cannot hold (anything but letters, digits and "_") is written as
    ``-<hex code>-``, so that two different parts never share a name."""
    return ".".join(re.sub(r"[^A-Za-z0-9_]", lambda m: f"-{ord(m[0]):x}-", p) for p in parts)


def _result_unit(wc: WorstCase) -> dict[str, Any]:
    """The journal unit of a finished search: every field :func:`_from_unit` reads back."""
    return {
        "x": wc.x,
        "history": wc.history,
        "best_per_start": wc.best_per_start,
        "grad_u": wc.grad_u,
        "attrs": {"value": wc.value, "n_simulations": wc.n_simulations, "seconds": wc.seconds},
    }


def _from_unit(unit: dict[str, Any], controller: str, metric: str, box: Box, r: int) -> WorstCase:
    a = unit["attrs"]
    return WorstCase(
        controller=controller,
        metric=metric,
        box=box,
        x=unit["x"],
        value=float(a["value"]),
        history=unit["history"],
        best_per_start=unit["best_per_start"],
        grad_u=unit["grad_u"],
        n_disturbances=r,
        n_simulations=float(a["n_simulations"]),
        seconds=float(a["seconds"]),
    )


def search(
    config: StudyConfig,
    controller: str,
    metric: str,
    *,
    box: Box,
    starts: np.ndarray,
    steps: int,
    learning_rate: float,
    progress: Progress | None = None,
    label: str = "ascent",
    journal: Journal | None = None,
    unit: str = "search",
) -> WorstCase:
    """Projected Adam ascent of f on u in [0, 1]^d from ``starts`` [S, d] (box coordinates).

    Each start keeps its best point over the steps (gradient engine); those S points are
    re-evaluated with the forward engine and the largest is the worst case. For a formula
    requirement ``metric`` the ascent is on f = -rho and ``history``, ``best_per_start``
    and ``value`` are rho itself (the smallest is the worst), re-evaluated exactly. ``progress``
    (silent if None) shows phase ``label``, one step per ascent step of all S starts at
    once, with the best metric so far over the starts.

    With a ``journal``, each ascent step of all starts commits its state (u, the Adam state,
    the history and the best points so far) as unit ``<unit>.ascent``, and the finished
    search its result as unit ``unit``; a search found there resumes from its last step, or
    is read back whole, bitwise as if it had run uninterrupted (``seconds`` accumulates).
    """
    import optax  # the "tuning" extra

    t0 = time.perf_counter()
    u = np.clip(np.asarray(starts, float), 0.0, 1.0)
    s, r = len(u), config.worst_case.n_disturbances
    sign = sign_of(config, metric)
    opt = optax.adam(learning_rate)
    state = opt.init(jnp.asarray(u))
    history = np.empty((steps, s))
    best_u, best_f = u.copy(), np.full(s, -np.inf)
    best_g = np.zeros_like(u)
    k0, spent = 0, 0.0  # steps and seconds of an earlier, killed run of this search
    if journal is not None:
        done = journal.load(unit)
        if done is not None:
            return _from_unit(done, controller, metric, box, r)
        saved = journal.load(f"{unit}.ascent")
        if saved is not None:
            k0, spent = int(saved["attrs"]["step"]), float(saved["attrs"]["seconds"])
            u, best_u, best_f, best_g = (saved[k] for k in ("u", "best_u", "best_f", "best_g"))
            history[:k0] = saved["history"]
            leaves, tree = jax.tree_util.tree_flatten(state)
            adam = saved["adam"]
            state = jax.tree_util.tree_unflatten(
                tree, [jnp.asarray(adam[f"leaf_{i}"]) for i in range(len(leaves))]
            )
    p = silent(progress)
    p.phase(label, steps, "step", done=k0)
    for k in range(k0, steps):
        f, g = objective_and_grad(config, controller, box, u=u, metric=metric)
        history[k] = f if sign > 0 else -f
        better = f > best_f
        best_f = np.where(better, f, best_f)
        best_u[better], best_g[better] = u[better], g[better]
        p.update(starts=s, best=float(sign * np.max(best_f)))
        # optax minimises: ascend f by descending -f; then project back onto the box.
        g = np.where(np.isfinite(g), g, 0.0)
        updates, state = opt.update(jnp.asarray(-g), state, jnp.asarray(u))
        u = np.clip(np.asarray(optax.apply_updates(jnp.asarray(u), updates)), 0.0, 1.0)
        if journal is not None:
            leaves = jax.tree_util.tree_leaves(state)
            journal.save(
                f"{unit}.ascent",
                {
                    "u": u,
                    "best_u": best_u,
                    "best_f": best_f,
                    "best_g": best_g,
                    "history": history[: k + 1],
                    "adam": {f"leaf_{i}": np.asarray(v) for i, v in enumerate(leaves)},
                    "attrs": {"step": k + 1, "seconds": spent + time.perf_counter() - t0},
                },
            )
    p.end()
    xs = box.to_x(best_u)
    fwd = forward_values(config, controller, box, x=xs, metric=metric)
    i = int(np.argmax(fwd if sign > 0 else -fwd))
    wc = WorstCase(
        controller=controller,
        metric=metric,
        box=box,
        x=xs[i],
        value=float(fwd[i]),
        history=history,
        best_per_start=fwd,
        grad_u=best_g[i],
        n_disturbances=r,
        n_simulations=float(steps * s * r * GRADIENT_COST + s * r),
        seconds=spent + time.perf_counter() - t0,
    )
    if journal is not None:
        journal.save(unit, _result_unit(wc))
    return wc


def mc_starts(
    samples: dict[str, np.ndarray] | None, values: np.ndarray | None, box: Box, *, n: int
) -> np.ndarray:
    """Box coordinates [<= n, d] of the n worst Monte Carlo samples (largest ``values`` [N]
    first: pass :func:`sample_values`, whose failed samples are +inf; NaN counts as +inf
    too); empty without samples."""
    if not samples or values is None or n <= 0:
        return np.zeros((0, len(box.names)))
    v = np.where(np.isnan(values), np.inf, values)
    idx = np.argsort(-v, kind="stable")[:n]
    x = np.stack([np.asarray(samples[nm], float)[idx] for nm in box.names], axis=1)
    return box.to_u(x)


def _starts(config: StudyConfig, box: Box, mc_u: np.ndarray, n: int) -> np.ndarray:
    """Half the starts (rounded up) from the Monte Carlo worst, the rest random."""
    take = mc_u[: -(-n // 2)]
    rand = random_starts(config, n - len(take), len(box.names))
    return np.concatenate([take, rand]) if len(take) else rand


def worst_case(
    config: StudyConfig,
    controller: str,
    metric: str,
    *,
    mc_u: np.ndarray,
    box: Box | None = None,
    progress: Progress | None = None,
    journal: Journal | None = None,
) -> WorstCase:
    """The full search with the ``[worst_case]`` settings in ``box`` (default: the support
    box), started from ``mc_u`` [m, d] (the file's worst samples, box coordinates) and
    random points; ``progress`` and ``journal`` (units ``<controller>.<metric>``) as in
    :func:`search`."""
    w = config.worst_case
    box = support_box(config) if box is None else box
    starts = _starts(config, box, mc_u, w.n_starts)
    return search(
        config,
        controller,
        metric,
        box=box,
        starts=starts,
        steps=w.steps,
        learning_rate=w.learning_rate,
        progress=progress,
        label=f"{controller}: ascent from {len(starts)} starts",
        journal=journal,
        unit=unit_name(controller, metric),
    )


# ----------------------------------------------------------------------------------------
# The margin


@dataclasses.dataclass(frozen=True)
class Margin:
    """The bisection bracket: the worst case meets ``metric <= limit`` (a formula requirement
    ``metric``: rho >= ``limit``, 0) at ``alpha_lo`` and breaks it at ``alpha_hi`` (None
    when even alpha = 1 meets it); ``at_hi`` is the worst case found at alpha_hi."""

    controller: str
    metric: str
    limit: float
    alpha_lo: float
    alpha_hi: float | None
    at_hi: WorstCase | None
    at_one: WorstCase  # the search in the unscaled box (alpha = 1)
    n_searches: int
    n_simulations: float
    seconds: float
    formula: str = ""  # the formula of a formula requirement, "" for a metric

    def tree(self) -> dict[str, Any]:
        # a metric's margin names its metric (as it always did); a formula's its requirement
        what = (
            {"requirement": self.metric, "formula": self.formula}
            if self.formula
            else {"metric": self.metric}
        )
        attrs: dict[str, Any] = what | {
            "limit": self.limit,
            "alpha_lo": self.alpha_lo,
            "n_searches": self.n_searches,
            "n_simulations": self.n_simulations,
            "seconds": self.seconds,
        }
        out: dict[str, Any] = {"attrs": attrs}
        if self.at_hi is None:
            attrs["meets_at_study_box"] = True  # no alpha_hi: the study's box itself passes
        else:
            attrs["meets_at_study_box"] = False
            attrs["alpha_hi"] = self.alpha_hi
            attrs["value_hi"] = self.at_hi.value
            out["params"] = {"attrs": self.at_hi.params}
        return out


def margin(
    config: StudyConfig,
    controller: str,
    metric: str,
    *,
    limit: float,
    box: Box,
    mc_u: np.ndarray,
    seeds: Sequence[np.ndarray] = (),
    progress: Progress | None = None,
    what: str = "",
    journal: Journal | None = None,
    unit: str = "",
) -> Margin:
    """Largest alpha in [0, 1] at which the worst case of ``box.scaled(alpha)`` meets
    ``metric <= limit`` (a formula requirement ``metric``: its worst rho >= ``limit``, which
    is 0), bracketed to :data:`ALPHA_TOL` by bisection.

    Each search (alpha = 1 first) uses the ``margin_starts``/``margin_steps`` settings and
    starts from the previous violating plant (at alpha = 1: ``seeds`` [d] plants, e.g. the
    file's ``/worst_case`` plant), then the Monte Carlo worst samples (``mc_u``, coordinates
    of ``box``), mapped into the scaled box, then random points. alpha = 0 is the nominal plant alone: if it fails,
    alpha_lo = alpha_hi = 0. ``progress`` (silent if None) shows each search as a phase
    named ``what`` (default: controller and metric), the bisection step and its alpha.

    With a ``journal``, each bisection step's search is a :func:`search` of units
    ``<unit>.search_<step>`` (``unit`` defaults to ``<controller>.<metric>``) and the nominal
    plant's value is unit ``<unit>.nominal``: a rerun reads the finished steps back and
    replays the bracket from their values, bitwise; ``seconds`` adds those of the steps read
    back.
    """
    t0 = time.perf_counter()
    w = config.worst_case
    n_sim, n_search = 0.0, 0
    unit = unit or unit_name(controller, metric)
    sign = sign_of(config, metric)
    formulas = dict(getattr(getattr(config, "requirements", None), "formulas", ()))
    text = formulas.get(metric, "") if sign < 0 else ""

    def breaks(value: float) -> bool:
        return sign * value > sign * limit  # a metric above its limit, rho below it

    resumed_s = 0.0  # the seconds of the steps read back from the journal

    def elapsed() -> float:
        return resumed_s + time.perf_counter() - t0

    def run(alpha: float, seed_x: list[np.ndarray]) -> WorstCase:
        nonlocal n_sim, n_search, resumed_s
        b = box.scaled(alpha)
        mc_x = box.to_x(mc_u) if len(mc_u) else np.zeros((0, len(box.names)))
        guided = [b.to_u(x[None]) for x in seed_x] + [b.to_u(mc_x)]
        starts = np.concatenate(guided)[: w.margin_starts]
        if len(starts) < w.margin_starts:
            rand = random_starts(config, w.margin_starts - len(starts), len(box.names))
            starts = np.concatenate([starts, rand])
        label = f"{what or controller + ' ' + metric}: bisection {n_search}, alpha {alpha:.4g}"
        step = f"{unit}.search_{n_search:02d}"
        t = time.perf_counter()
        wc = search(
            config,
            controller,
            metric,
            box=b,
            starts=starts,
            steps=w.margin_steps,
            learning_rate=w.learning_rate,
            progress=progress,
            label=label,
            journal=journal,
            unit=step,
        )
        resumed_s += max(wc.seconds - (time.perf_counter() - t), 0.0)
        n_sim, n_search = n_sim + wc.n_simulations, n_search + 1
        return wc

    at_one = hi_wc = run(1.0, list(seeds))
    if not breaks(hi_wc.value):
        return Margin(
            controller,
            metric,
            limit,
            1.0,
            None,
            None,
            at_one,
            n_search,
            n_sim,
            elapsed(),
            text,
        )
    saved = None if journal is None else journal.load(f"{unit}.nominal")
    if saved is not None:
        nominal = saved["value"]
    else:
        nominal = forward_values(config, controller, box, x=box.nominal[None], metric=metric)[0]
        if journal is not None:
            journal.save(f"{unit}.nominal", {"value": nominal})
    n_sim += config.worst_case.n_disturbances
    lo, hi = 0.0, 1.0
    if breaks(nominal):
        point = dataclasses.replace(
            hi_wc, box=box.scaled(0.0), x=box.nominal.copy(), value=float(nominal)
        )
        return Margin(
            controller,
            metric,
            limit,
            0.0,
            0.0,
            point,
            at_one,
            n_search,
            n_sim,
            elapsed(),
            text,
        )
    while hi - lo > ALPHA_TOL:
        mid = 0.5 * (lo + hi)
        wc = run(mid, [hi_wc.x])
        if breaks(wc.value):
            hi, hi_wc = mid, wc
        else:
            lo = mid
    return Margin(
        controller, metric, limit, lo, hi, hi_wc, at_one, n_search, n_sim, elapsed(), text
    )


def influence_ranking(
    box: Box, gsa: dict[str, Any] | None, grad_u: np.ndarray
) -> tuple[list[str], str]:
    """The uncertain parameters, most influential first, and where the ranking comes from:
    the total Sobol index ST of ``/gsa/<controller>`` when given, else |df/du| at the worst
    case (the change of f across the whole box width, to first order)."""
    flat = {n for j, n in enumerate(box.names) if box.hi[j] <= box.lo[j]}
    if gsa is not None and "names" in gsa and "ST" in gsa:
        st = dict(zip((str(n) for n in gsa["names"]), np.asarray(gsa["ST"], float)))
        ranked = sorted((n for n in box.names if n in st and n not in flat), key=lambda n: -st[n])
        return ranked, "sobol ST (/gsa)"
    order = np.argsort(-np.abs(grad_u), kind="stable")
    return [box.names[j] for j in order if box.names[j] not in flat], "gradient |df/du|"


# ----------------------------------------------------------------------------------------
# Output trees (``/worst_case``, ``/margin``; docs/results-format in docs/model.md)


def worst_case_signals(
    config: StudyConfig, results: dict[str, WorstCase]
) -> dict[str, dict[str, np.ndarray]]:
    """The trajectory of each controller at its worst plant, for the report's figure: the
    forward engine (:func:`ductjax.engine.montecarlo.evaluate`, as the nominal run) with the plant
    set to ``results[c].x`` and the first of the R shared disturbance draws.

    Returns:
        controller -> {signal name (``SIGNAL_NAMES``): [K] float}, the layout of ``/nominal``.
        Its metric can be below ``value``, the max over all R draws.
    """
    key, engine = disturbance_keys(config)[:1], mc.prepare(config)
    out = {}
    for c, wc in results.items():
        _, sig = mc.evaluate(
            engine, c, _draws(wc.box, wc.x[None], 1), disturbance_keys=key, observe=mc._signals
        )
        out[c] = {k: np.asarray(v[0]) for k, v in zip(mc.SIGNAL_NAMES, sig)}
    return out


def worst_case_tree(
    wc: WorstCase,
    mc_max: float,
    cross: dict[str, float],
    *,
    signals: dict[str, np.ndarray] | None = None,
    formula: str = "",
) -> dict[str, Any]:
    """The ``/worst_case/<controller>/`` group for :func:`ductjax.store.write_group`;
    ``signals`` (name -> [K], :func:`worst_case_signals`) become its ``signals/`` subgroup.

    With ``formula`` (the search of that formula requirement, ``wc.metric`` its name), the
    ``/worst_case/<controller>/requirements/<name>/`` group: the same members, with
    ``requirement`` and ``formula`` for ``metric``, ``value`` the worst rho and ``mc_min``
    (``mc_max`` here: the smallest rho of the Monte Carlo samples) for ``mc_max``."""
    faces = wc.box.faces(wc.x)
    extra = {} if signals is None else {"signals": dict(signals)}
    if formula:
        what = {"requirement": wc.metric, "formula": formula, "value": wc.value}
        what |= {"mc_min": mc_max}
        objective = "min over the shared disturbance draws of the exact robustness rho"
    else:
        what = {"metric": wc.metric, "value": wc.value, "mc_max": mc_max}
        objective = "max over the shared disturbance draws"
    return extra | {
        "attrs": what
        | {
            "n_simulations": wc.n_simulations,
            "gradient_cost": GRADIENT_COST,
            "objective": objective,
            "n_disturbances": wc.n_disturbances,
            "n_starts": wc.history.shape[1],
            "faces": ", ".join(f"{k} {v}" for k, v in faces.items()) or "interior",
            "seconds": wc.seconds,
        },
        "params": {"attrs": wc.params},
        "history": wc.history,
        "best_per_start": wc.best_per_start,
        "cross": {"attrs": dict(cross)},
    }


def run_worst_case(
    config: StudyConfig,
    ctrls: Sequence[str],
    metric: str,
    *,
    samples: Any,
    metrics: Any,
    progress: Progress | None = None,
    journal: Journal | None = None,
) -> tuple[dict[str, WorstCase], dict[str, dict[str, float]]]:
    """Search each controller of ``ctrls``, then evaluate every study controller at every
    worst plant found: cross[c][w] = f of controller c at w's worst plant (forward).

    With a ``journal``, each controller's search commits its units as in :func:`worst_case`
    and each row of the cross table is unit ``cross.<controller>.<metric>`` (values [ctrls]),
    so that a rerun computes only what is missing."""
    box = support_box(config)
    results = {}
    sign = sign_of(config, metric)
    for c in ctrls:
        values = sample_objective(metrics.get(c), metric, sign)
        mc_u = mc_starts(samples, values, box, n=config.worst_case.n_starts)
        results[c] = worst_case(
            config, c, metric, mc_u=mc_u, box=box, progress=progress, journal=journal
        )
    cross: dict[str, dict[str, float]] = {}
    for c in ctrls:
        row = unit_name("cross", c, metric)
        saved = None if journal is None else journal.load(row)
        if saved is not None:
            cross[c] = dict(zip(results, (float(v) for v in saved["values"])))
            continue
        cross[c] = {}
        for w, wc in results.items():
            cross[c][w] = (
                wc.value
                if c == w
                else float(forward_values(config, c, box, x=wc.x[None], metric=metric)[0])
            )
        if journal is not None:
            journal.save(row, {"values": np.array([cross[c][w] for w in results])})
    return results, cross
