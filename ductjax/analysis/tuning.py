"""Gradient-based robust gain tuning of one controller (``ductjax tune``).

Over the training samples i = 0..n_train-1 (their plants and disturbance sequences fixed, as
in the study) the tuner minimises

    F(g) = mean_i m_i + lambda CVaR_0.9(m) + mu mean_i effort_i

with m = ``[tuning] metric``, lambda = ``cvar_weight`` and mu = ``effort_weight``.
CVaR_0.9 is the mean of the worst 10 % of the samples, the boundary sample weighted by its
fraction (so that it is exact for any n). A sample that diverges stays in F: its frozen state
keeps falling behind the reference, so its metric keeps growing and divergence is penalised
rather than dropped.

Parameters: theta_j = log g_j for the gains that must stay positive (every gain but k3, when
its initial value is > 0), theta_j = g_j otherwise. Every gain of the controller is tuned.
Adam (optax) on theta. The gradient is one reverse pass per piece of :data:`TRAIN_PIECE`
training samples (:func:`ductjax.engine.autodiff.batch_pullback`), the pieces over every device.

The tuned gains (the iterate with the lowest training objective) are judged on held-out
samples n_train..n_train+n_heldout-1, disjoint from the training ones, against the initial
gains on the same samples (a paired comparison on common random numbers).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from ductjax.base.progress import Progress, silent
from ductjax.engine import autodiff as ad
from ductjax.engine import montecarlo as mc
from ductjax.model.config import StudyConfig
from ductjax.model.metrics import STATUS_OK
from ductjax.model.params import GAIN_NAMES, GainSet

if TYPE_CHECKING:
    from ductjax.store.journal import Journal

__all__ = [
    "ALPHA",
    "cvar",
    "objective",
    "train_indices",
    "heldout_indices",
    "TuningResult",
    "tune",
    "gains_toml",
]

ALPHA = 0.9  # CVaR level
#: Training samples per forward and reverse pass: a fixed split (not the chunk size nor the
#: device count), so the gradient, summed piece by piece in order, depends on neither.
TRAIN_PIECE = 32
#: The bootstrap streams of the held-out statistics: ``[seed, HELDOUT_STREAM, 0 | 1 | 2]``
#: for the initial gains, the tuned gains and their paired difference (docs/model.md §8).
HELDOUT_STREAM = 7
_LINEAR = ("k3",)  # may be 0 or change sign (k3 = 0 in the paper), so not in log-space


def cvar(x: Any, alpha: float = ALPHA) -> Any:
    """CVaR_alpha of the samples x [n]: the mean of the worst (1 - alpha) n of them, the
    boundary sample weighted by its fraction. Differentiable almost everywhere (sort)."""
    n = x.shape[0]
    k = n * (1.0 - alpha)
    w = jnp.clip(k - jnp.arange(n), 0.0, 1.0)
    return jnp.sum(w * jnp.sort(x)[::-1]) / k


def objective(values: Any, status: Any, weights: Any) -> Any:
    """F of the module docstring; values [2, n] = (metric, effort), weights = (lambda, mu)."""
    lam, mu = weights
    return jnp.mean(values[0]) + lam * cvar(values[0]) + mu * jnp.mean(values[1])


def train_indices(config: StudyConfig) -> np.ndarray:
    return np.arange(config.tuning.n_train)


def heldout_indices(config: StudyConfig) -> np.ndarray:
    t = config.tuning
    return np.arange(t.n_train, t.n_train + t.n_heldout)


def _log_mask(names: tuple[str, ...], g0: np.ndarray) -> np.ndarray:
    """The gains tuned in log-space (every positive one but those in :data:`_LINEAR`)."""
    return (g0 > 0) & np.array([k not in _LINEAR for k in names], bool)


@dataclasses.dataclass(frozen=True)
class TuningResult:
    """One tuning run; gain arrays are [n_gains] in ``gain_names`` order (the controller's)."""

    controller: str
    metric: str
    gain_names: tuple[str, ...]
    initial: np.ndarray
    tuned: np.ndarray
    history: np.ndarray  # [steps + 1] training objective at iterates 0..steps
    gain_history: np.ndarray  # [steps + 1, n_gains]
    tuned_step: int
    train: np.ndarray  # training sample indices
    heldout: np.ndarray  # held-out sample indices
    heldout_initial: np.ndarray  # [n_heldout] metric with the initial gains
    heldout_tuned: np.ndarray
    heldout_stats: dict[str, float]
    seconds: float

    def tree(self, config: StudyConfig) -> dict[str, Any]:
        t = config.tuning
        return {
            "gain_names": np.array(self.gain_names),
            "initial": self.initial,
            "tuned": self.tuned,
            "history": self.history,
            "gain_history": self.gain_history,
            "heldout_initial": self.heldout_initial,
            "heldout_tuned": self.heldout_tuned,
            "attrs": {
                "metric": self.metric,
                "steps": t.steps,
                "learning_rate": t.learning_rate,
                "cvar_alpha": ALPHA,
                "cvar_weight": t.cvar_weight,
                "effort_weight": t.effort_weight,
                "optimizer": "optax.adam on log g (k3 and non-positive gains linear)",
                "tuned_step": self.tuned_step,
                "train_start": int(self.train[0]),
                "train_stop": int(self.train[-1]) + 1,
                "heldout_start": int(self.heldout[0]),
                "heldout_stop": int(self.heldout[-1]) + 1,
                "seconds": self.seconds,
                **self.heldout_stats,
            },
        }


def _heldout_stats(
    config: StudyConfig, a: np.ndarray, sa: np.ndarray, b: np.ndarray, sb: np.ndarray
) -> dict[str, float]:
    """J with the initial (a) and tuned (b) gains on the held-out samples, their 95 % CIs and
    the paired improvement a - b over the samples where both are ok."""
    from ductjax.base import stats

    seed = config.study.seed
    ok_a, ok_b = sa == STATUS_OK, sb == STATUS_OK
    ia = stats.summarize(a, ok_a, np.random.default_rng([seed, HELDOUT_STREAM, 0]))
    ib = stats.summarize(b, ok_b, np.random.default_rng([seed, HELDOUT_STREAM, 1]))
    d = stats.paired_difference(
        a, b, ok_a & ok_b, rng=np.random.default_rng([seed, HELDOUT_STREAM, 2])
    )
    return {
        "heldout_J_initial": ia["mean"],
        "heldout_J_initial_ci95_lo": ia["ci95_lo"],
        "heldout_J_initial_ci95_hi": ia["ci95_hi"],
        "heldout_n_ok_initial": ia["n_ok"],
        "heldout_J_tuned": ib["mean"],
        "heldout_J_tuned_ci95_lo": ib["ci95_lo"],
        "heldout_J_tuned_ci95_hi": ib["ci95_hi"],
        "heldout_n_ok_tuned": ib["n_ok"],
        "heldout_improvement": d["mean"],
        "heldout_improvement_ci95_lo": d["ci95_lo"],
        "heldout_improvement_ci95_hi": d["ci95_hi"],
        "heldout_win_rate": d["win_rate"],
    }


def _heldout_tasks(
    config: StudyConfig, controller: str, gains: GainSet, idx: np.ndarray
) -> list[Callable[[], tuple]]:
    """The held-out evaluation of ``gains`` on samples ``idx``, one task per chunk."""
    size, engine = min(config.study.chunk_size, len(idx)), mc.prepare(config)
    cparams = ad.controller_params(engine, controller, gains)

    def chunk(r: tuple[int, int]) -> tuple:
        batch = ad.Batch.of(engine, controller, idx[r[0] : r[1]], size=size)
        out = ad.batch_metrics(cparams, batch, (config.tuning.metric,))
        return out.values[0], out.status

    return [functools.partial(chunk, r) for r in ad.chunk_ranges(len(idx), size)]


@jax.jit
def _objective_and_cotangent(values: Any, weights: Any) -> tuple[Any, Any]:
    """F (:func:`objective`) of values [2, n] and dF/dvalues [2, n]."""
    return jax.value_and_grad(objective)(values, None, weights)


def _objective_and_grad(
    cparams: Any, pieces: list[ad.Batch], names: tuple[str, str], weights: Any
) -> tuple[float, np.ndarray]:
    """F and dF/dgains [n_gains] over the training pieces: their forward passes over every
    device, F and its cotangent from all their metrics, then their reverse passes over every
    device, the gain gradients summed piece by piece in order (so neither depends on the
    device count)."""
    passes = ad.on_every_device(lambda b: ad.batch_pullback(cparams, b, names), pieces)
    value, ct = _objective_and_cotangent(
        jnp.asarray(np.concatenate([pb.values for pb in passes], axis=1)), weights
    )
    ct = np.asarray(ct)
    bounds = np.cumsum([0] + [b.n for b in pieces])
    grads = ad.on_every_device(
        lambda j: passes[j](ct[:, bounds[j] : bounds[j + 1]])[0], list(range(len(pieces)))
    )
    g_bar = np.zeros_like(grads[0])
    for g in grads:
        g_bar = g_bar + g
    return float(value), g_bar


def _step_unit(controller: str, step: int) -> str:
    return f"{controller}_step_{step:05d}"


def _last_step(journal: Journal | None, controller: str, steps: int) -> tuple[int, Any]:
    """The last descent step of ``controller`` committed to ``journal`` and its unit, or
    (-1, None)."""
    if journal is None:
        return -1, None
    done = set(journal.units())
    last = max((s for s in range(steps + 1) if _step_unit(controller, s) in done), default=-1)
    return last, journal.load(_step_unit(controller, last)) if last >= 0 else None


def tune(
    config: StudyConfig,
    *,
    log: Any = None,
    progress: Progress | None = None,
    journal: Journal | None = None,
) -> TuningResult:
    """Run the tuner of ``[tuning]`` from the study's gains.

    Args:
        config: the study.
        log: called with (step, objective) after each evaluation, if given.
        progress: display (silent if None) of the phases ``descend`` (one step per
            evaluation: the objective and the best so far) and ``held-out`` (one step per
            chunk of the held-out evaluation of the initial and the tuned gains).
        journal: if given, each descent step is committed to it (``<controller>_step_<k>``:
            the history so far, the next iterate and the Adam state), and the descent
            continues after the last committed step, bitwise as if never stopped. The
            result's ``seconds`` are this call's.
    """
    p = silent(progress)
    import optax  # the "tuning" extra

    t0 = time.perf_counter()
    t = config.tuning
    controller, names = t.controller, (t.metric, "effort")
    start = config.gains_of(controller)
    g0 = ad.gains_array(start)
    logm = _log_mask(start.names, g0)
    theta = np.where(logm, np.log(np.where(logm, g0, 1.0)), g0)
    # CVaR couples the training samples, so each step runs every piece's forward pass, then
    # every reverse pass. With checkpointing the reverse pass costs ~2 MB per 60 s sample:
    # n_train = 1000 needs about 2 GB (docs/performance.md).
    train, engine = train_indices(config), mc.prepare(config)
    pieces = [
        ad.Batch.of(engine, controller, train[a:b], size=TRAIN_PIECE)
        for a, b in ad.chunk_ranges(len(train), TRAIN_PIECE)
    ]
    weights = (jnp.asarray(t.cvar_weight), jnp.asarray(t.effort_weight))
    # The descent's two programs (unless a journal holds every step already) and the
    # held-out one compile at once, one per device.
    last, unit = _last_step(journal, controller, t.steps)
    held = heldout_indices(config)
    size = min(config.study.chunk_size, len(held))
    cparams0 = ad.controller_params(engine, controller, start)
    held_batch = ad.Batch.of(engine, controller, held[:size], size=size)
    ad.compile_ahead(
        [(cparams0, held_batch, (t.metric,), None, None)],
        [(cparams0, pieces[0], names)] if last < t.steps else [],
    )
    opt = optax.adam(t.learning_rate)
    state = opt.init(jnp.asarray(theta))

    history, gain_history = [], []
    if unit is not None:  # resume: the iterate, the Adam state and the history of step last
        history, gain_history = list(unit["history"]), list(unit["gain_history"])
        theta = unit["theta"]
        leaves = [unit["adam"][k] for k in sorted(unit["adam"]) if k != "attrs"]
        state = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(state), [jnp.asarray(x) for x in leaves]
        )
    p.phase("descend", t.steps + 1, "step", done=last + 1)
    for step in range(last + 1, t.steps + 1):
        g = np.where(logm, np.exp(theta), theta)
        cparams = ad.controller_params(engine, controller, ad.gains_from(start, g))
        value, g_bar = _objective_and_grad(cparams, pieces, names, weights)
        history.append(value)
        gain_history.append(g)
        if log is not None:
            log(step, value)
        p.update(objective=float(value), best=float(min(history)))
        if step < t.steps:
            grad = g_bar * np.where(logm, g, 1.0)  # chain rule dg/dtheta
            updates, state = opt.update(jnp.asarray(grad), state)
            theta = np.asarray(optax.apply_updates(jnp.asarray(theta), updates))
        if journal is not None:
            leaves = jax.tree_util.tree_leaves(state)
            journal.save(
                _step_unit(controller, step),
                {
                    "history": np.array(history),
                    "gain_history": np.array(gain_history),
                    "theta": theta,  # the next iterate (the last step's own at the end)
                    "adam": {f"{i:03d}": np.asarray(x) for i, x in enumerate(leaves)},
                    "attrs": {"step": step, "best_step": int(np.argmin(history))},
                },
            )

    best = int(np.argmin(history))
    tuned = gain_history[best]
    p.phase("held-out", 2 * len(ad.chunk_ranges(len(held), config.study.chunk_size)), "chunk")
    tasks = _heldout_tasks(config, controller, start, held)
    tasks += _heldout_tasks(config, controller, ad.gains_from(start, tuned), held)
    done = ad.on_every_device(lambda f: f(), tasks, lambda _: p.update())
    half = len(tasks) // 2
    a, sa = (np.concatenate(x) for x in zip(*done[:half]))
    b, sb = (np.concatenate(x) for x in zip(*done[half:]))
    p.end()
    return TuningResult(
        controller=controller,
        metric=t.metric,
        gain_names=start.names,
        initial=g0,
        tuned=tuned,
        history=np.array(history),
        gain_history=np.array(gain_history),
        tuned_step=best,
        train=train_indices(config),
        heldout=held,
        heldout_initial=a,
        heldout_tuned=b,
        heldout_stats=_heldout_stats(config, a, sa, b, sb),
        seconds=time.perf_counter() - t0,
    )


def gains_toml(r: TuningResult) -> str:
    """The tuned values as study-file tables, ready to paste: the shared gains in ``[gains]``,
    the controller's own ones in ``[gains.<controller>]``."""
    s = r.heldout_stats
    lines = [
        f"# ductjax tune: {r.controller}, metric {r.metric}, step {r.tuned_step} of "
        f"{len(r.history) - 1}",
        f"# held-out {r.metric} over samples {r.heldout[0]}..{r.heldout[-1]}: "
        f"{s['heldout_J_initial']:.6g} (initial) -> {s['heldout_J_tuned']:.6g} (tuned), "
        f"improvement {s['heldout_improvement']:.4g} "
        f"[{s['heldout_improvement_ci95_lo']:.4g}, {s['heldout_improvement_ci95_hi']:.4g}]",
    ]
    tuned = dict(zip(r.gain_names, r.tuned))
    shared = [k for k in r.gain_names if k in GAIN_NAMES]
    own = [k for k in r.gain_names if k not in GAIN_NAMES]
    if shared:
        lines += ["[gains]"] + [f"{k} = {float(tuned[k])!r}" for k in shared]
    if own:
        lines += [f"[gains.{r.controller}]"] + [f"{k} = {float(tuned[k])!r}" for k in own]
    return "\n".join(lines) + "\n"
