"""Where a requirement formula is violated, and the worst sample of each formula requirement
re-simulated at the control rate, so that the report can draw its trajectory with those
instants shaded (docs/model.md §16, "Where a formula is violated").

The report draws from the results file alone (docs/architecture.md), so ``ductjax run``
stores what it needs: for each controller and formula requirement, the verdict's worst sample
(``worst_samples[0]``: the lowest ρ, a sample whose status is not ok first) re-simulated on
the host after the study, its control-rate signals that the formula reads, and the mask of
the control steps at which the formula is violated, in
``/requirements/<controller>/<name>/worst`` (docs/results-format.md). :func:`add_worst`
writes those into the ``/requirements`` tree; ``verify``, which does not simulate, carries
them over (:func:`carry_worst`).

:func:`violated` is the definition, on any [N] signals: the *witness set* W(φ, S) of a
formula φ from the start samples S, the samples that show why φ fails where it fails,

- W(φ, S) = W(φ, F) with F = {k ∈ S : ρ(φ, k) < 0} (nothing where φ holds), and with the
  negations pushed down to the predicates first (``not always`` = ``eventually not``,
  De Morgan, ``not (φ -> ψ)`` = ``φ and not ψ``; the same ρ);
- ``always[a, b] φ``: W(φ, ⋃_{k ∈ F} [k + a, k + b] ∩ [0, N−1]), the samples in the windows
  where φ fails, followed into φ;
- ``eventually[a, b] φ``: W(φ, {u*(k) : k ∈ F}), u*(k) the first sample of the window where
  ρ(φ) is the largest (where φ came closest to holding); k itself where the window is empty;
- ``φ and ψ``, ``φ or ψ``: W(φ, F) ∪ W(ψ, F); ``φ -> ψ``: W(ψ, F) (it fails where φ holds and
  ψ fails);
- ``φ until[a, b] ψ``: its windows [k + a, k + b] ∩ [0, N−1], k where empty;
- a predicate, a boolean atom or its negation: F.

The violated samples of a formula are W(φ, {0}): not empty exactly where ρ(φ, 0) < 0. For
``always[0, T] (x <= c)`` they are the samples where x > c.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ductjax.base.lazyjax import jax, jnp
from ductjax.model import stl

__all__ = [
    "WORST",
    "violated",
    "intervals",
    "thresholds",
    "resimulate",
    "add_worst",
    "carry_worst",
]

#: the subgroup of ``/requirements/<controller>/<name>`` that holds its worst sample
WORST = "worst"


# ---------------------------------------------------------------------------------------------
# Where a formula is violated


_FLIP = {"<=": ">=", ">=": "<="}


def _pushed(node: stl.Node, negate: bool = False) -> stl.Node:
    """``node`` (negated if ``negate``) with its negations pushed down to the leaves; each
    node's robustness is the same number (min and max swap under negation exactly)."""
    if isinstance(node, stl.Not):
        return _pushed(node.arg, not negate)
    if isinstance(node, stl.Predicate):
        return dataclasses.replace(node, op=_FLIP[node.op]) if negate else node
    if isinstance(node, stl.And | stl.Or):
        swap = {stl.And: stl.Or, stl.Or: stl.And}[type(node)] if negate else type(node)
        return swap(_pushed(node.left, negate), _pushed(node.right, negate))
    if isinstance(node, stl.Implies):
        if negate:  # not (a -> b) = a and not b
            return stl.And(_pushed(node.left), _pushed(node.right, True))
        return stl.Implies(_pushed(node.left), _pushed(node.right))
    if isinstance(node, stl.Always | stl.Eventually):
        kind = type(node)
        if negate:
            kind = stl.Eventually if kind is stl.Always else stl.Always
        return kind(node.lo, node.hi, _pushed(node.arg, negate))
    if isinstance(node, stl.Until):
        pushed = stl.Until(node.lo, node.hi, _pushed(node.left), _pushed(node.right))
        return stl.Not(pushed) if negate else pushed
    return stl.Not(node) if negate else node  # a boolean atom


def _windows(starts: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """[N] bool: the samples in [k + lo, k + hi] ∩ [0, N−1] of the samples k of ``starts``."""
    n = len(starts)
    edges = np.zeros(n + 1, np.int64)
    k = np.flatnonzero(starts)
    a, b = k + lo, np.minimum(k + hi, n - 1) + 1
    keep = a < n
    np.add.at(edges, a[keep], 1)
    np.add.at(edges, b[keep], -1)
    return np.cumsum(edges[:n]) > 0


def violated(monitor: stl.Monitor, signals: Mapping[str, Any]) -> np.ndarray:
    """The samples at which ``monitor``'s formula is violated: [N] bool, the witness set of
    the module's docstring from t = 0; any of them is True exactly where ρ < 0.

    Args:
        monitor: a compiled formula (:func:`ductjax.model.stl.compile`).
        signals: signal name -> [N] array, as :meth:`ductjax.model.stl.Monitor.robustness` takes.
    """
    n = monitor.n_steps
    rho_of: dict[int, np.ndarray] = {}

    def rho(node: stl.Node) -> np.ndarray:
        if id(node) not in rho_of:
            sub = dataclasses.replace(monitor, tree=node)
            rho_of[id(node)] = np.asarray(sub.robustness(signals), np.float64)
        return rho_of[id(node)]

    def witness(node: stl.Node, starts: np.ndarray) -> np.ndarray:
        fails = starts & (rho(node) < 0)
        if not fails.any():
            return fails
        if isinstance(node, stl.And | stl.Or):
            return witness(node.left, fails) | witness(node.right, fails)
        if isinstance(node, stl.Implies):
            return witness(node.right, fails)
        if isinstance(node, stl.Always):
            return witness(node.arg, _windows(fails, node.lo, node.hi))
        if isinstance(node, stl.Eventually):
            inner, own = np.zeros(n, bool), np.zeros(n, bool)
            r = rho(node.arg)
            for k in np.flatnonzero(fails):
                a, b = k + node.lo, min(k + node.hi, n - 1)
                if a > b:
                    own[k] = True  # a window past the last sample: it fails right there
                else:
                    inner[a + int(np.argmax(r[a : b + 1]))] = True
            return own | witness(node.arg, inner)
        if isinstance(node, stl.Until):
            empty = fails & (np.arange(n) + node.lo >= n)  # a window past the last sample
            return _windows(fails, node.lo, node.hi) | empty
        return fails  # a predicate, an atom or a negated atom

    start = np.zeros(n, bool)
    start[0] = True
    return witness(_pushed(monitor.tree), start)


def intervals(mask: np.ndarray, t: np.ndarray, dt: float) -> np.ndarray:
    """The runs of True in ``mask`` [N] as [m, 2] time intervals [t_first, t_last + dt) [s]:
    each violated control step k stands for its period [t_k, t_k + dt)."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    first, last = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    t = np.asarray(t, np.float64)
    return np.stack([t[first], t[last] + dt], axis=1) if len(first) else np.zeros((0, 2))


def thresholds(monitor: stl.Monitor) -> list[tuple[str, float, bool]]:
    """The (signal, c, absolute) of each distinct predicate of the formula, in order: the
    levels a figure of its signals marks."""
    out: list[tuple[str, float, bool]] = []

    def walk(node: stl.Node) -> None:
        if isinstance(node, stl.Predicate):
            item = (node.signal, node.c, node.absolute)
            if item not in out:
                out.append(item)
        for f in ("arg", "left", "right"):
            if hasattr(node, f):
                walk(getattr(node, f))

    walk(monitor.tree)
    return out


# ---------------------------------------------------------------------------------------------
# The worst samples, re-simulated at the control rate


def _everything(s: Any) -> Any:
    return s


def _values(plants: Any, rec: Any, path: Any, dt: Any, *, names: tuple[str, ...]) -> tuple:
    """The registry's signals ``names`` of [n, N] kept signals ``rec`` (:class:`Signals`),
    each [n, N]: every control step rebuilt as the rollout builds it (the true state, the
    reference at t_k, the tracking error), the applied torque standing for the commanded one."""
    from ductjax.model import signals as S
    from ductjax.model.plant import PlantState
    from ductjax.model.tracking import tracking_error

    def one(plant: Any, r: Any) -> tuple:
        state = PlantState(r.X, r.Y, r.phi, r.v, r.omega)
        ref = path.sample(r.t)
        tau = jnp.stack([r.tau_R, r.tau_L])
        e = tracking_error(state, ref)
        step = S.Step(r.t, dt, state, ref, e, r.ev, r.eomega, tau, tau, plant, path)
        return S.evaluate(names, step)

    return jax.vmap(lambda p, rs: jax.vmap(lambda r: one(p, r))(rs))(plants, rec)


_JITS: dict[str, Any] = {}
#: a batch of the re-simulation is padded to a multiple of this (the engine's lane width:
#: XLA's CPU kernels for 1 or 4 samples differ in the last bits, docs/performance.md)
_LANES = 8


def _jitted() -> dict[str, Any]:
    if not _JITS:
        from ductjax.engine import montecarlo as mc

        static = ("controller", "grid", "observe", "unroll", "monitors")
        _JITS["rollout"] = jax.jit(mc.batch_rollout, static_argnames=static)
        _JITS["values"] = jax.jit(_values, static_argnames=("names",))
    return _JITS


def _rollout_request(engine: Any, controller: Any, indices: Sequence[int]) -> tuple:
    """(jitted, tag, args, static) of the rollout of samples ``indices`` with every control
    step kept, padded to a multiple of :data:`_LANES` (:mod:`ductjax.engine.programs`'s request)."""
    from ductjax.engine import montecarlo as mc

    c = engine.controller(controller)
    idx = np.asarray(indices, np.int64)
    take = idx[np.minimum(np.arange(-(-len(idx) // _LANES) * _LANES), len(idx) - 1)]
    _, keys = mc.sample_keys(engine.study.seed, take)
    plants = mc.plant_batch(engine, mc.draw_samples(engine, take), len(take))
    args = (plants, mc.controller_params(engine, c), engine.path, keys, engine.sensor)
    static = dict(controller=c, grid=mc.time_grid(engine, 1), observe=_everything)
    return _jitted()["rollout"], "worst-rollout", args, static


def resimulate(
    engine: Any, controller: Any, indices: Sequence[int], *, names: Sequence[str]
) -> list[dict[str, np.ndarray]]:
    """The signals ``names`` of the registry (:mod:`ductjax.model.signals`) and ``t`` at every
    control step ([N] each) of Monte Carlo samples ``indices`` under ``controller``, one dict
    per sample: the study's rollout run again with every control step kept.

    The registry's values are computed from the kept signals as the rollout computes them,
    the commanded torque taken as the applied one: the same ``saturated``, since |clip(τ)| ≥
    τ_max exactly where |τ| ≥ τ_max. These are other compiled programs than the study's,
    so a value may differ from the study's in the last bits (the ``rho`` attribute of
    ``worst`` shows it). Both go through :mod:`ductjax.engine.programs` (compiled once, kept in
    the executable store)."""
    from ductjax.engine import montecarlo as mc
    from ductjax.engine import programs

    engine = mc.prepare(engine)
    device = jax.local_devices()[0]
    request = _rollout_request(engine, controller, indices)
    f, tag, args, static = request
    _, rec = programs.run(f, tag, args, static=static, device=device)
    names = tuple(s for s in names if s != "t")
    dt = jnp.asarray(engine.grid.dt, engine.dtype)
    plants = request[2][0]
    got = programs.run(
        _jitted()["values"],
        "worst-signals",
        (plants, rec, engine.path, dt),
        static={"names": names},
        device=device,
    )
    t = np.asarray(rec.t)
    return [
        {"t": t[i]} | {k: np.asarray(v[i]) for k, v in zip(names, got)} for i in range(len(indices))
    ]


def add_worst(engine: Any, tree: dict[str, Any]) -> dict[str, Any]:
    """The ``/requirements`` tree ``tree`` (:func:`ductjax.engine.verdicts.requirements_tree`) with,
    in each controller's formula requirement, the group ``worst``: its worst sample
    re-simulated (:func:`resimulate`), with attributes ``sample`` (its index) and ``rho`` (ρ
    of the re-simulated signals, the stored ``rho[sample]`` to rounding), and the datasets
    ``t`` [N] [s], each signal the formula reads [N] and ``violated`` [N] bool
    (:func:`violated`). One re-simulation per controller, of its distinct worst samples.
    ``tree`` is returned, changed in place; without formulas, as it was."""
    from ductjax.engine import montecarlo as mc
    from ductjax.engine import programs

    engine = mc.prepare(engine)
    monitors = dict(zip(engine.formula_names, engine.monitors))
    if not monitors:
        return tree
    worst_of = {
        c: {
            name: int(tree[c][name]["worst_samples"][0])
            for name in monitors
            if len(tree[c][name]["worst_samples"])
        }
        for c in tree["attrs"]["controllers"]
    }
    samples = {c: sorted(set(w.values())) for c, w in worst_of.items() if w}
    # the controllers' programs compiled at once, one per device (as the study's are)
    programs.compile_ahead([_rollout_request(engine, c, k) for c, k in samples.items()])
    for c, worst in worst_of.items():
        if not worst:
            continue
        names = sorted({s for name in worst for s in monitors[name].signals})
        runs = dict(zip(samples[c], resimulate(engine, c, samples[c], names=names)))
        for name, k in worst.items():
            mon, sig = monitors[name], runs[k]
            tree[c][name][WORST] = {
                "attrs": {"sample": k, "rho": float(mon.rho(sig))},
                "t": np.asarray(sig["t"], np.float64),
                **{s: np.asarray(sig[s]) for s in mon.signals if s != "t"},
                "violated": violated(mon, sig),
            }
    return tree


def carry_worst(tree: dict[str, Any], stored: Mapping[str, Any]) -> dict[str, Any]:
    """``tree`` with the ``worst`` groups of the stored ``/requirements`` tree ``stored``
    where they are still its worst samples (``verify`` re-derives the verdicts without
    simulating: the same ρ, so the same worst samples). Returned, changed in place."""
    for c in tree.get("attrs", {}).get("controllers", []):
        for name, v in tree.get(c, {}).items():
            old = stored.get(c, {}).get(name, {}).get(WORST)
            if old and "formula" in v["attrs"] and len(v["worst_samples"]):
                if int(old["attrs"]["sample"]) == int(v["worst_samples"][0]):
                    v[WORST] = old
    return tree
