"""Requirements as signal temporal logic (STL) formulas over the per-control-step signals of
one rollout, and their exact quantitative robustness (docs/model.md, "Requirements as
formulas").

:func:`compile` parses a formula once (with lark), checks it against the known signals, the
control period and the horizon, and returns a :class:`Monitor`, whose methods are pure JAX
functions of a dict of [N] signal arrays, usable under ``jax.jit``, ``jax.vmap`` and
``jax.grad``:

- :meth:`Monitor.rho`: the robustness rho at t = 0, exact (min and max only), in the unit of
  the formula's predicates: >= 0 where the formula holds, < 0 where it fails;
- :meth:`Monitor.robustness`: rho at every sample t_k = k dt, [N];
- :meth:`Monitor.smooth_rho`: a smooth surrogate (log-sum-exp with a temperature) for
  gradient searches only; the reported value is always :meth:`Monitor.rho`.

The semantics are those of rtamt's discrete-time offline monitor (``tests/test_stl.py``
checks it on random formulas and signals): windows are cut at the last sample, ``until``
asks its left operand to hold strictly before the instant its right operand holds, and a
boolean signal's robustness is +inf where true and -inf where false.

Windowed min and max (and the ``until`` recursion) are evaluated over the whole [N] arrays by
a doubling scheme: a window of w samples is the ordered combination of the blocks of the
binary decomposition of w, each block built from two of half its size, so a window costs
O(N log w) array operations with static shifts and no Python loop over samples.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import lark

from ductjax.base.lazyjax import jax, jnp

__all__ = [
    "FormulaError",
    "Monitor",
    "Node",
    "Predicate",
    "Atom",
    "Not",
    "And",
    "Or",
    "Implies",
    "Always",
    "Eventually",
    "Until",
    "BOUND_TOLERANCE",
    "SIGNAL_KINDS",
    "compile",
]

#: A bound in seconds is a whole number k of control periods when |bound/dt - k| <= this.
BOUND_TOLERANCE = 1e-9
#: The kinds of signal a formula may read: "real" ones are compared with a number, "bool"
#: ones are atoms.
SIGNAL_KINDS = ("real", "bool")


class FormulaError(ValueError):
    """A formula that does not parse or does not fit the study: one line naming the
    requirement, the column (1-based) and what was expected there."""

    def __init__(self, name: str | None, column: int, message: str) -> None:
        where = f"[requirements.{name}] formula" if name else "formula"
        super().__init__(f"{where}, column {column}: {message}")
        self.name, self.column = name, column


# The grammar, loosest binding first: `->` (right-associative), `or`, `and`, `until`
# (between two unary formulas, not chained), then the prefix operators `not`, `always[a, b]`
# and `eventually[a, b]`, which bind tightest: `always[0, T] p -> q` is
# `(always[0, T] p) -> q`.
_GRAMMAR = r"""
?start: formula
?formula: disj
        | disj IMPLIES formula                  -> implies
?disj: conj
     | disj OR conj                             -> or_
?conj: until
     | conj AND until                           -> and_
?until: unary
      | unary UNTIL interval unary              -> until
?unary: atom
      | NOT unary                               -> not_
      | ALWAYS interval unary                   -> always
      | EVENTUALLY interval unary               -> eventually
?atom: LPAR formula RPAR                        -> parens
     | NAME                                     -> signal
     | NAME CMP SIGNED_NUMBER                   -> compare
     | ABS LPAR NAME RPAR CMP SIGNED_NUMBER     -> abs_compare
interval: LSQB bound COMMA bound RSQB
bound: NUMBER | HORIZON | HORIZON MINUS NUMBER

IMPLIES: "->"
OR: "or"
AND: "and"
NOT: "not"
UNTIL: "until"
ALWAYS: "always"
EVENTUALLY: "eventually"
ABS: "abs"
HORIZON: "T"
MINUS: "-"
CMP: "<=" | ">=" | "<" | ">"
LPAR: "("
RPAR: ")"
LSQB: "["
RSQB: "]"
COMMA: ","
NAME: /[A-Za-z_][A-Za-z0-9_]*/
%import common.NUMBER
%import common.SIGNED_NUMBER
%import common.WS
%ignore WS
"""

#: What each terminal reads as in an error message.
_TERMINAL_WORDS = {
    "IMPLIES": "'->'",
    "OR": "'or'",
    "AND": "'and'",
    "NOT": "'not'",
    "UNTIL": "'until'",
    "ALWAYS": "'always'",
    "EVENTUALLY": "'eventually'",
    "ABS": "'abs'",
    "HORIZON": "'T'",
    "MINUS": "'-'",
    "CMP": "a comparison (<=, >=, <, >)",
    "LPAR": "'('",
    "RPAR": "')'",
    "LSQB": "'['",
    "RSQB": "']'",
    "COMMA": "','",
    "NAME": "a signal name",
    "NUMBER": "a number",
    "SIGNED_NUMBER": "a number",
    "$END": "the end of the formula",
}


_PARSER: lark.Lark | None = None


def _parser() -> lark.Lark:
    """The LALR parser of :data:`_GRAMMAR`, built on first use (a few ms)."""
    global _PARSER
    if _PARSER is None:
        _PARSER = lark.Lark(_GRAMMAR, parser="lalr", maybe_placeholders=False)
    return _PARSER


# ---------------------------------------------------------------------------------------------
# The formula tree, with every bound in control steps


class Node:
    """A node of a compiled formula."""


@dataclass(frozen=True)
class Predicate(Node):
    """``signal <= c`` (rho = c - x), ``signal >= c`` (rho = x - c), ``abs(signal) <= c``
    (rho = c - |x|) or ``abs(signal) >= c`` (rho = |x| - c). ``<`` and ``>`` read as ``<=``
    and ``>=``: the robustness is the same, and rho = 0 counts as holding."""

    signal: str
    op: str  # "<=" or ">="
    c: float
    absolute: bool = False


@dataclass(frozen=True)
class Atom(Node):
    """A boolean signal: rho = +inf where it is true, -inf where it is false."""

    signal: str


@dataclass(frozen=True)
class Not(Node):
    """rho = -rho_arg."""

    arg: Node


@dataclass(frozen=True)
class _Binary(Node):
    left: Node
    right: Node


class And(_Binary):
    """rho = min(left, right)."""


class Or(_Binary):
    """rho = max(left, right)."""


class Implies(_Binary):
    """rho = max(-left, right)."""


@dataclass(frozen=True)
class _Timed(Node):
    lo: int  # the window's bounds, in control steps
    hi: int
    arg: Node


class Always(_Timed):
    """rho(t) = min of rho_arg over the samples t + lo .. t + hi (cut at the last one)."""


class Eventually(_Timed):
    """rho(t) = max of rho_arg over the samples t + lo .. t + hi (cut at the last one)."""


@dataclass(frozen=True)
class Until(Node):
    """rho(t) = max over s in lo..hi of min(rho_right(t + s), min of rho_left over the
    samples t .. t + s - 1), the samples past the last one left out."""

    lo: int
    hi: int
    left: Node
    right: Node


# ---------------------------------------------------------------------------------------------
# Parsing and checking


@dataclass(frozen=True)
class _Context:
    name: str | None
    text: str
    dt: float
    n_steps: int
    kinds: Mapping[str, str]

    def fail(self, column: int, message: str) -> FormulaError:
        return FormulaError(self.name, column, message)


def _expected(names: set[str] | frozenset[str]) -> str:
    words = sorted({_TERMINAL_WORDS.get(n, n) for n in names})
    if len(words) < 2:
        return words[0] if words else "nothing"
    return ", ".join(words[:-1]) + " or " + words[-1]


def _parse(ctx: _Context) -> lark.Tree:
    try:
        return _parser().parse(ctx.text)
    except lark.exceptions.UnexpectedCharacters as e:
        found = ctx.text[e.pos_in_stream] if e.pos_in_stream < len(ctx.text) else ""
        raise ctx.fail(
            e.column, f"expected {_expected(e.allowed or set())}, found {found!r}"
        ) from None
    except lark.exceptions.UnexpectedToken as e:
        tok = e.token
        if tok.type == "$END":
            column, found = len(ctx.text) + 1, "the end of the formula"
        else:
            column, found = tok.column, repr(str(tok))
        raise ctx.fail(column, f"expected {_expected(e.expected)}, found {found}") from None
    except lark.exceptions.UnexpectedEOF as e:  # pragma: no cover - LALR raises UnexpectedToken
        raise ctx.fail(len(ctx.text) + 1, f"expected {_expected(set(e.expected))}") from None


def _signal(ctx: _Context, tok: lark.Token, want: str) -> str:
    """The signal named by ``tok``, checked to be known and of kind ``want``."""
    name = str(tok)
    kind = ctx.kinds.get(name)
    if kind is None:
        known = ", ".join(sorted(ctx.kinds)) or "none"
        raise ctx.fail(tok.column, f"unknown signal {name!r}; the known signals are: {known}")
    if kind != want:
        if kind == "bool":
            msg = (
                f"{name!r} is a boolean signal: write it alone as an atom "
                f"({name}, not {name}), not compared with a number"
            )
        else:
            msg = (
                f"{name!r} is a real-valued signal: compare it with a number "
                f"(e.g. {name} <= 0.01), it is not an atom"
            )
        raise ctx.fail(tok.column, msg)
    return name


def _steps(ctx: _Context, tok: lark.Token) -> int:
    """A bound in seconds as a whole number of control steps."""
    seconds = float(tok)
    k = round(seconds / ctx.dt)
    if abs(seconds / ctx.dt - k) > BOUND_TOLERANCE:
        raise ctx.fail(
            tok.column,
            f"expected a bound that is a whole number of control periods (dt = {ctx.dt:g} s), "
            f"found {seconds:g} s = {seconds / ctx.dt:.6g} dt",
        )
    return k


def _bound(ctx: _Context, tree: lark.Tree) -> tuple[int, int]:
    """A bound (seconds, T or T - seconds) in control steps, and its column."""
    first = tree.children[0]
    if first.type != "HORIZON":
        return _steps(ctx, first), first.column
    if len(tree.children) == 1:
        return ctx.n_steps, first.column
    k = ctx.n_steps - _steps(ctx, tree.children[2])
    if k < 0:
        raise ctx.fail(
            first.column,
            f"expected a bound >= 0, found {str(tree.children[2])} s before the start "
            f"(T = {ctx.n_steps * ctx.dt:g} s)",
        )
    return k, first.column


def _interval(ctx: _Context, tree: lark.Tree) -> tuple[int, int]:
    _, lo_tree, _, hi_tree, _ = tree.children
    (lo, lo_col), (hi, hi_col) = _bound(ctx, lo_tree), _bound(ctx, hi_tree)
    if hi > ctx.n_steps:
        raise ctx.fail(
            hi_col,
            f"expected an upper bound within the horizon T = {ctx.n_steps * ctx.dt:g} s, "
            f"found {hi * ctx.dt:g} s",
        )
    if lo > hi:
        raise ctx.fail(
            lo_col,
            f"expected a lower bound <= the upper bound {hi * ctx.dt:g} s, found {lo * ctx.dt:g} s",
        )
    return lo, hi


def _build(ctx: _Context, tree: lark.Tree) -> Node:
    """The checked formula tree of a parse tree."""
    kids = tree.children
    rule = tree.data
    if rule == "parens":
        return _build(ctx, kids[1])
    if rule == "signal":
        return Atom(_signal(ctx, kids[0], "bool"))
    if rule == "compare":
        name, cmp, num = kids
        return Predicate(_signal(ctx, name, "real"), "<=" if "<" in cmp else ">=", float(num))
    if rule == "abs_compare":
        _, _, name, _, cmp, num = kids
        op = "<=" if "<" in cmp else ">="
        return Predicate(_signal(ctx, name, "real"), op, float(num), absolute=True)
    if rule == "not_":
        return Not(_build(ctx, kids[1]))
    if rule in ("always", "eventually"):
        lo, hi = _interval(ctx, kids[1])
        cls = Always if rule == "always" else Eventually
        return cls(lo, hi, _build(ctx, kids[2]))
    if rule == "until":
        lo, hi = _interval(ctx, kids[2])
        return Until(lo, hi, _build(ctx, kids[0]), _build(ctx, kids[3]))
    binary = {"implies": Implies, "or_": Or, "and_": And}[rule]
    return binary(_build(ctx, kids[0]), _build(ctx, kids[2]))


def _signals_of(node: Node) -> set[str]:
    if isinstance(node, Predicate | Atom):
        return {node.signal}
    out: set[str] = set()
    for f in ("arg", "left", "right"):
        if hasattr(node, f):
            out |= _signals_of(getattr(node, f))
    return out


# ---------------------------------------------------------------------------------------------
# Evaluation


class _Lattice(NamedTuple):
    """min and max of two arrays, and of all the elements of one array."""

    min2: Callable[[Any, Any], Any]
    max2: Callable[[Any, Any], Any]
    min_all: Callable[[Any], Any]
    max_all: Callable[[Any], Any]


@functools.cache
def _exact() -> _Lattice:
    """The exact min and max (a function: JAX is imported at the first evaluation)."""
    return _Lattice(jnp.minimum, jnp.maximum, jnp.min, jnp.max)


def _smooth(temperature: float) -> _Lattice:
    """Soft min and max at ``temperature`` (the predicates' unit): max_tau(x) =
    tau log sum exp(x / tau), within tau log n above the max of n values."""
    tau = temperature

    def max2(a, b):
        return tau * jnp.logaddexp(a / tau, b / tau)

    def max_all(x):
        return tau * jax.nn.logsumexp(x / tau)

    return _Lattice(lambda a, b: -max2(-a, -b), max2, lambda x: -max_all(-x), max_all)


def _shift(x: jax.Array, k: int, pad: float) -> jax.Array:
    """[N] ``x`` shifted left by ``k`` >= 0 samples: out[i] = x[i + k], ``pad`` past the end.

    Traced (under jit or vmap): static slices; a dynamic_slice becomes a gather under vmap,
    1.5x slower on the CPU. Eager: one dynamic_slice of x padded to 2N, the same shapes for
    every k, so that each primitive compiles once rather than once per shift. The values are
    the same: both only move data."""
    n = x.shape[0]
    if k == 0:
        return x
    if k >= n:
        return jnp.full_like(x, pad)
    if isinstance(x, jax.core.Tracer):
        return jnp.concatenate([x[k:], jnp.full((k,), pad, x.dtype)])
    padded = jnp.concatenate([x, jnp.full((n,), pad, x.dtype)])
    return jax.lax.dynamic_slice(padded, (k,), (n,))


def _window(combine: Callable, xs: tuple, width: int, pads: tuple) -> tuple:
    """out[i] = xs[i] (+) xs[i + 1] (+) ... (+) xs[i + width - 1], for an associative
    ``combine`` ((+)) over tuples of [N] arrays, with ``pads`` (its identity) past the end.

    The window is the left-to-right combination of the blocks of the binary decomposition of
    ``width``; the block of 2^(j+1) samples is two blocks of 2^j: O(N log width)."""

    def shift(t, k):
        return tuple(_shift(x, k, p) for x, p in zip(t, pads))

    width = min(width, xs[0].shape[0])
    out, offset, block, size = None, 0, xs, 1
    while width:
        if width & 1:
            part = shift(block, offset)
            out = part if out is None else combine(out, part)
            offset += size
        width >>= 1
        if width:
            block = combine(block, shift(block, size))
            size *= 2
    return out


def _until_pair(lat: _Lattice) -> Callable:
    """The composition of the steps y -> max(r, min(l, y)) of the until recursion: (r1, l1)
    then (r2, l2) is (max(r1, min(l1, r2)), min(l1, l2)) (distributivity of min and max)."""

    def combine(a, b):
        (r1, l1), (r2, l2) = a, b
        return lat.max2(r1, lat.min2(l1, r2)), lat.min2(l1, l2)

    return combine


def _eval(node: Node, x: Mapping[str, jax.Array], first: bool, lat: _Lattice) -> jax.Array:
    """The robustness of ``node`` at every sample ([N]), or at t = 0 only (``first``: [])."""
    inf = jnp.inf
    if isinstance(node, Predicate):
        v = x[node.signal][0] if first else x[node.signal]
        v = jnp.abs(v) if node.absolute else v
        return node.c - v if node.op == "<=" else v - node.c
    if isinstance(node, Atom):
        b = x[node.signal][0] if first else x[node.signal]
        return jnp.where(b, inf, -inf)
    if isinstance(node, Not):
        return -_eval(node.arg, x, first, lat)
    if isinstance(node, And | Or | Implies):
        a = _eval(node.left, x, first, lat)
        b = _eval(node.right, x, first, lat)
        if isinstance(node, And):
            return lat.min2(a, b)
        return lat.max2(-a if isinstance(node, Implies) else a, b)
    if isinstance(node, Always | Eventually):
        is_min = isinstance(node, Always)
        v = _eval(node.arg, x, False, lat)
        pad = inf if is_min else -inf
        if first:  # one reduction over the samples lo..hi, cut at the last one
            k = jnp.arange(v.shape[0])
            part = jnp.where((k >= node.lo) & (k <= node.hi), v, pad)
            return (lat.min_all if is_min else lat.max_all)(part)
        combine = lat.min2 if is_min else lat.max2
        width = node.hi - node.lo + 1
        if lat is _exact() and node.hi >= v.shape[0] - 1:
            # The window reaches the last sample from every k: a suffix min (max) from k + lo,
            # one O(N) scan instead of the O(N log w) doubling; the same values (min and max
            # only select).
            cum = jax.lax.cummin if is_min else jax.lax.cummax
            return _shift(cum(v, reverse=True), node.lo, pad)
        (out,) = _window(
            lambda a, b: (combine(a[0], b[0]),), (_shift(v, node.lo, pad),), width, (pad,)
        )
        return out
    if isinstance(node, Until):
        left = _eval(node.left, x, False, lat)
        right = _eval(node.right, x, False, lat)
        # U(t) = max over s in [lo, hi] of min(right(t+s), min of left over [t, t+s-1])
        #      = min(G(t), V(t+lo)): G the min of left over [t, t+lo-1], V the until [0, hi-lo]
        bounded, _ = _window(_until_pair(lat), (right, left), node.hi - node.lo + 1, (-inf, inf))
        out = _shift(bounded, node.lo, -inf)
        if node.lo > 0:
            (hold,) = _window(lambda a, b: (lat.min2(a[0], b[0]),), (left,), node.lo, (inf,))
            out = lat.min2(hold, out)
        return out[0] if first else out
    raise TypeError(f"not a formula node: {node!r}")  # pragma: no cover


@dataclass(frozen=True)
class Monitor:
    """A compiled formula. Its methods take ``signals``, a mapping from signal name to [N]
    array (N = ``n_steps``; real signals float64, boolean ones bool or 0/1), read the
    signals the formula names (``signals``) and ignore the others."""

    formula: str
    tree: Node
    dt: float
    n_steps: int
    signals: tuple[str, ...]
    kinds: Mapping[str, str] = field(repr=False, compare=False, hash=False)
    name: str | None = None

    def _inputs(self, signals: Mapping[str, Any]) -> dict[str, jax.Array]:
        out = {}
        for s in self.signals:
            if s not in signals:
                raise ValueError(
                    f"formula {self.formula!r}: no signal {s!r} given (given: "
                    f"{', '.join(sorted(signals)) or 'none'})"
                )
            v = jnp.asarray(signals[s])
            if v.shape != (self.n_steps,):
                raise ValueError(
                    f"formula {self.formula!r}: signal {s!r} has shape {v.shape}, expected "
                    f"({self.n_steps},)"
                )
            out[s] = v.astype(bool) if self.kinds[s] == "bool" else v
        return out

    def rho(self, signals: Mapping[str, Any]) -> jax.Array:
        """The exact robustness at t = 0: [] (>= 0 where the formula holds)."""
        return _eval(self.tree, self._inputs(signals), True, _exact())

    def robustness(self, signals: Mapping[str, Any]) -> jax.Array:
        """The exact robustness at every sample t_k = k dt: [N]."""
        return _eval(self.tree, self._inputs(signals), False, _exact())

    def smooth_rho(self, signals: Mapping[str, Any], *, temperature: float) -> jax.Array:
        """A smooth surrogate of :meth:`rho` for gradient searches: every min and max
        replaced by a log-sum-exp at ``temperature`` (> 0, in the predicates' unit); it tends
        to :meth:`rho` as the temperature goes to 0. Never a reported value."""
        if not (temperature > 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature: expected a finite number > 0, got {temperature!r}")
        return _eval(self.tree, self._inputs(signals), True, _smooth(float(temperature)))


def compile(
    formula: str,
    dt: float,
    n_steps: int,
    *,
    signals_known: Mapping[str, str],
    name: str | None = None,
) -> Monitor:
    """Parse and check ``formula`` for a rollout of ``n_steps`` control steps of period
    ``dt`` [s] (horizon T = n_steps dt).

    Args:
        formula: the formula's text (grammar in docs/model.md, "Requirements as formulas").
        dt: the control period [s], > 0; every bound must be a whole number of periods.
        n_steps: N, the samples k = 0 .. N-1 of every signal.
        signals_known: signal name -> "real" (compared with a number) or "bool" (an atom).
        name: the requirement's name, for the error messages.

    Raises:
        FormulaError: the formula does not parse, names an unknown signal, uses a boolean
            signal in a comparison or a real one as an atom, or has a bound that is not a
            whole number of periods, beyond the horizon or above its window's upper bound.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt: expected a finite number > 0, got {dt!r}")
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps: expected a whole number >= 1, got {n_steps!r}")
    bad = {k: v for k, v in signals_known.items() if v not in SIGNAL_KINDS}
    if bad:
        raise ValueError(f"signals_known: kinds must be 'real' or 'bool', got {bad}")
    kinds = dict(signals_known)
    ctx = _Context(name, formula, float(dt), int(n_steps), kinds)
    tree = _build(ctx, _parse(ctx))
    return Monitor(
        formula=formula,
        tree=tree,
        dt=float(dt),
        n_steps=int(n_steps),
        signals=tuple(sorted(_signals_of(tree))),
        kinds=kinds,
        name=name,
    )
