"""``ductjax gsa``: global variance-based sensitivity (Sobol indices) of a per-trajectory metric
with respect to the study's uncertain parameters, for each controller.

For a metric Y = f(X_1..X_D) of the D uncertain plant parameters (``[uncertainty]``),

    S1_i = Var(E[Y | X_i]) / Var(Y)                first order: X_i alone
    ST_i = E[Var(Y | X_~i)] / Var(Y)               total: X_i with all its interactions

SALib (the ``gsa`` extra) draws the Saltelli design, N (D + 2) rows for a base sample N, from
the study's distributions (each one's :meth:`ductjax.model.distributions.Distribution.salib`:
uniform -> 'unif' on [lo, hi], normal -> 'norm' with [mean, std], a truncated normal ->
'truncnorm'),
and estimates the indices with bootstrap 95% intervals. ductjax evaluates the rows in padded
batches of ``[study] chunk_size`` with the Monte Carlo engine.

Every row sees the same brush-disturbance sequence, the nominal run's (key index
:data:`ductjax.engine.montecarlo.NOMINAL_INDEX` of the study seed), so Y is a deterministic function
of the parameters and the indices apportion the parameters' effect, not disturbance noise.
A parameter with zero spread (a support of one point: uniform lo = hi, normal std = 0) is
held at its value and left out of the analysis. The Sobol design and the bootstrap are seeded with the study seed.

The command (``ductjax.commands.gsa``) writes them to ``/gsa/<controller>/`` (docs/results-format.md): ``names``, ``S1``,
``S1_conf``, ``ST``, ``ST_conf`` [D] and ``values`` [n_evaluations] (Y of each row), with attrs
``metric``, ``n_base``, ``n_evaluations``, ``n_not_ok``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ductjax.base.progress import Progress, silent

if TYPE_CHECKING:
    from ductjax.store.journal import Journal

__all__ = [
    "sobol_problem",
    "sobol_indices",
    "evaluate_rows",
    "run_gsa",
]

CONF_LEVEL = 0.95
NUM_RESAMPLES = 200
#: the stream of the study seed that seeds the bootstrap (:func:`bootstrap_seed`)
BOOTSTRAP_STREAM = 11


# ----------------------------------------------------------------------------------------
# The Sobol machinery (no ductjax in it; tested on the Ishigami function)


def sobol_problem(uncertainty: Sequence[Any]) -> tuple[dict[str, Any], dict[str, float]]:
    """The SALib problem of the uncertain parameters with a spread, and the fixed values of
    those without one.

    Args:
        uncertainty: :class:`ductjax.model.config.Uncertain` entries (name, dist).

    Returns:
        (problem with ``num_vars``, ``names``, ``bounds``, ``dists``; name -> fixed value).
    """
    names, bounds, dists, fixed = [], [], [], {}
    for u in uncertainty:
        if u.dist.fixed:
            fixed[u.name] = u.dist.support[0]
            continue
        names.append(u.name)
        dist, numbers = u.dist.salib()
        bounds.append(numbers)
        dists.append(dist)
    problem = {"num_vars": len(names), "names": names, "bounds": bounds, "dists": dists}
    return problem, fixed


def bootstrap_seed(seed: int) -> int:
    """The seed of SALib's bootstrap of the confidence half-widths, from the study seed: never
    0, since SALib's ``analyze`` treats a seed of 0 as none and draws unseeded resamples (the
    study seed is 0 by default, and its intervals then changed from run to run)."""
    return int(np.random.SeedSequence([seed, BOOTSTRAP_STREAM]).generate_state(1)[0]) or 1


def sobol_indices(
    problem: Mapping[str, Any],
    evaluate: Callable[[np.ndarray], np.ndarray],
    n_base: int,
    *,
    seed: int,
    num_resamples: int = NUM_RESAMPLES,
) -> dict[str, np.ndarray]:
    """First-order and total Sobol indices of ``evaluate`` with their confidence half-widths.

    Args:
        problem: a SALib problem.
        evaluate: rows [n, D] -> values [n].
        n_base: Saltelli base sample N (a power of 2).
        seed: seeds the scrambled Sobol design and the bootstrap.

    Returns:
        S1, S1_conf, ST, ST_conf [D]; values [N (D + 2)], the evaluations.
    """
    from SALib.analyze import sobol as analyze
    from SALib.sample import sobol as sample

    rows = sample.sample(dict(problem), n_base, calc_second_order=False, scramble=True, seed=seed)
    values = np.asarray(evaluate(rows), dtype=np.float64)
    si = analyze.analyze(
        dict(problem),
        values,
        calc_second_order=False,
        num_resamples=num_resamples,
        conf_level=CONF_LEVEL,
        seed=bootstrap_seed(seed),
    )
    out = {k: np.asarray(si[k], dtype=np.float64) for k in ("S1", "S1_conf", "ST", "ST_conf")}
    out["values"] = values
    return out


# ----------------------------------------------------------------------------------------
# ductjax as the model


def _no_signals(s: Any) -> tuple[()]:
    return ()


def _block_unit(unit: str, k: int) -> str:
    """The journal unit of batch k (rows k chunk_size.. of the Saltelli design)."""
    return f"{unit}_{k:05d}"


def _committed_rows(journal: Journal | None, unit: str, n: int, size: int) -> int:
    """How many of n rows, in batches of ``size``, ``journal`` holds already."""
    if journal is None:
        return 0
    have = set(journal.units())
    return sum(min(size, n - s) for s in range(0, n, size) if _block_unit(unit, s // size) in have)


def evaluate_rows(
    config: Any,
    controller: str,
    names: Sequence[str],
    *,
    rows: np.ndarray,
    fixed: Mapping[str, float] | None = None,
    progress: Progress | None = None,
    journal: Journal | None = None,
    unit: str = "block",
) -> dict[str, np.ndarray]:
    """Every metric (name -> [n]) of the plants whose ``names`` parameters are ``rows`` [n, D],
    run in batches of ``chunk_size`` (the last one padded) on the nominal disturbance;
    ``progress`` (if given, in a phase of the caller) counts the rows run. With ``journal``
    each batch's metrics are committed as ``<unit>_<k>`` (:func:`_block_unit`), and a batch
    committed already is read back instead of run."""
    import jax

    from ductjax.engine import montecarlo as mc
    from ductjax.model.metrics import METRIC_NAMES

    size, engine = config.study.chunk_size, mc.prepare(config)
    _, key = mc.sample_keys(engine.study.seed, np.array([mc.NOMINAL_INDEX], np.uint32))
    chunks = []
    for start in range(0, len(rows), size):
        done = None if journal is None else journal.load(_block_unit(unit, start // size))
        if done is not None:
            chunks.append([done[k] for k in METRIC_NAMES])
            continue
        block = rows[start : start + size]
        draws = {k: block[:, j] for j, k in enumerate(names)}
        draws |= {k: np.full(len(block), v) for k, v in (fixed or {}).items()}
        keys = jax.numpy.repeat(key, len(block), axis=0)
        m, _ = mc.evaluate(
            engine, controller, draws, disturbance_keys=keys, pad_to=size, observe=_no_signals
        )
        chunks.append(m)
        if journal is not None:
            journal.save(_block_unit(unit, start // size), dict(zip(METRIC_NAMES, m)))
        silent(progress).update(len(block))
    return {k: np.concatenate([c[i] for c in chunks]) for i, k in enumerate(METRIC_NAMES)}


def run_gsa(
    config: Any,
    n_base: int,
    metric: str = "pos_rms",
    *,
    progress: Progress | None = None,
    journal: Journal | None = None,
) -> dict[str, dict[str, Any]]:
    """Sobol indices of ``metric`` for every controller of the study; ``progress`` (silent if
    None) shows one phase ``<controller>: Saltelli design`` per controller, in samples. With
    ``journal`` each batch of the design's evaluations is committed to it
    (``<controller>_block_<k>``) and read back by a rerun: the result is bitwise the same.

    Returns:
        controller -> {names, S1, S1_conf, ST, ST_conf, values, attrs}.
    """
    from ductjax.model.config import StudyError
    from ductjax.model.metrics import STATUS_OK

    problem, fixed = sobol_problem(config.uncertainty)
    if problem["num_vars"] == 0:
        raise StudyError("[uncertainty]: no parameter has a spread; nothing to analyse")
    out = {}
    for c in config.controller_names:
        status: list[np.ndarray] = []

        def evaluate(rows, c=c, status=status):
            p, unit, size = silent(progress), f"{c}_block", config.study.chunk_size
            done = _committed_rows(journal, unit, len(rows), size)
            p.phase(f"{c}: Saltelli design", len(rows), "sample", done=done)
            m = evaluate_rows(
                config,
                c,
                problem["names"],
                rows=rows,
                fixed=fixed,
                progress=p,
                journal=journal,
                unit=unit,
            )
            p.end()
            status.append(m["status"])
            return m[metric]

        res = sobol_indices(problem, evaluate, n_base, seed=config.study.seed)
        res["names"] = np.array(problem["names"])
        res["attrs"] = {
            "metric": metric,
            "n_base": n_base,
            "n_evaluations": len(res["values"]),
            "n_not_ok": int((status[0] != STATUS_OK).sum()),
            "conf_level": CONF_LEVEL,
            "fixed": ", ".join(f"{k} = {v!r}" for k, v in fixed.items()),
        }
        out[c] = res
    return out
