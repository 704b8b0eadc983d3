"""Requirements as STL formulas (ductjax/model/stl.py, docs/model.md "Requirements as formulas"):
the exact robustness against rtamt's discrete-time offline monitor on fixed and random
formulas, the pos_max sugar bit for bit, gradients against central differences, and the
refusal of bad formulas."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ductjax.engine import verdicts
from ductjax.model import stl

rtamt = pytest.importorskip("rtamt")

DT = 0.01  # the control period [s] (docs/model.md §5)
DT_MS = 10
N = 240  # samples per signal: >= 200
KINDS = {"x": "real", "y": "real", "p": "bool", "q": "bool"}

# The duct requirements of the brief, on the signals they name.
DUCT_KINDS = {
    "e_pos": "real",
    "wall_clearance": "real",
    "saturated": "bool",
    "in_corner": "bool",
    "corner_exit": "bool",
}
DUCT_FORMULAS = (
    "always[0, T] (wall_clearance >= 0.01)",
    "always[0, T] (corner_exit -> eventually[0, 3] always[0, 1] (e_pos <= 0.01))",
    "not eventually[0, T] always[0, 0.5] saturated",
)


def _signals(seed: int, n: int = N, *, grid: bool = False) -> dict[str, np.ndarray]:
    """Random signals: x and y real (on a coarse grid when ``grid``, so that ties are
    common), p and q boolean with runs of a few samples."""
    rng = np.random.default_rng(seed)
    out = {}
    for s in ("x", "y"):
        v = np.cumsum(rng.normal(0.0, 0.3, n)) + rng.normal(0, 1)
        out[s] = np.round(v * 4) / 4 if grid else v
    for s in ("p", "q"):
        out[s] = np.repeat(rng.random(n // 4 + 1) < 0.5, 4)[:n]
    return out


def _rtamt(formula: str, signals: dict[str, np.ndarray], kinds=KINDS) -> np.ndarray:
    """rtamt's robustness of ``formula`` (its syntax) at every sample, with the booleans as
    +inf / -inf (docs/model.md: the robustness of a boolean atom)."""
    spec = rtamt.StlDiscreteTimeSpecification()
    for s in kinds:
        spec.declare_var(s, "float")
    spec.set_sampling_period(DT_MS, "ms", 0.1)
    spec.spec = formula
    spec.parse()
    n = len(next(iter(signals.values())))
    data = {"time": [k * DT for k in range(n)]}
    for s, kind in kinds.items():  # fresh lists: rtamt extends a variable's list in place
        v = signals[s]
        data[s] = (
            [math.inf if b else -math.inf for b in v] if kind == "bool" else list(map(float, v))
        )
    return np.array([r for _, r in spec.evaluate(data)])


def _ours(formula: str, signals, kinds=KINDS, n=N) -> tuple[np.ndarray, float]:
    m = stl.compile(formula, DT, n, signals_known=kinds)
    return np.asarray(m.robustness(signals)), float(m.rho(signals))


def _assert_agree(ours_trace, ours_rho, theirs):
    assert ours_trace.shape == theirs.shape
    # agree to 1e-12 where finite (in fact bit for bit: both select among the same values),
    # and in sign where infinite
    np.testing.assert_allclose(ours_trace, theirs, rtol=0, atol=1e-12)
    assert ours_rho == theirs[0] or abs(ours_rho - theirs[0]) <= 1e-12


# Each formula in our syntax and rtamt's, bounds in seconds and in ms (dt = 10 ms, T = 2.4 s):
# nested until and always/eventually, windows touching the start and the end of the horizon,
# negation and implication.
FIXED = (
    ("always[0, T] (x <= 1.5)", "always[0ms:2400ms]((x <= 1.5))"),
    ("eventually[2.3, T] (x >= 0)", "eventually[2300ms:2400ms]((x >= 0))"),
    ("always[0, 0] (abs(x) <= 2)", "always[0ms:0ms]((abs(x) <= 2))"),
    (
        "always[0, T - 0.3] eventually[0, 0.3] (x >= 0)",
        "always[0ms:2100ms](eventually[0ms:300ms]((x >= 0)))",
    ),
    (
        "always[0, T] (p -> eventually[0, 0.3] always[0, 0.1] (y <= 0.5))",
        "always[0ms:2400ms]((p -> eventually[0ms:300ms](always[0ms:100ms]((y <= 0.5)))))",
    ),
    (
        "not eventually[0, T] always[0, 0.05] q",
        "not (eventually[0ms:2400ms](always[0ms:50ms](q)))",
    ),
    ("(x >= -1) until[0, 0.2] (y <= 0)", "((x >= -1) until[0ms:200ms] (y <= 0))"),
    ("(x >= -1) until[0.05, 0.25] p", "((x >= -1) until[50ms:250ms] p)"),
    (
        "always[0, T] ((x <= 2) until[0.01, 0.15] ((y >= -1) until[0, 0.1] not q))",
        "always[0ms:2400ms](((x <= 2) until[10ms:150ms] ((y >= -1) until[0ms:100ms] (not q))))",
    ),
    (
        "eventually[1, T] (p and (x > 0)) or always[0.5, 2] (abs(y) < 3)",
        "(eventually[1000ms:2400ms]((p and (x > 0)))) or (always[500ms:2000ms]((abs(y) < 3)))",
    ),
    (
        "(eventually[0, 0.2] q) until[0.1, 0.3] (always[0, T] (x <= 5) -> not p)",
        "((eventually[0ms:200ms](q)) until[100ms:300ms] ((always[0ms:2400ms]((x <= 5))) -> (not p)))",
    ),
)


@pytest.mark.parametrize("ours,theirs", FIXED, ids=[f for f, _ in FIXED])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixed_formulas_agree_with_rtamt(ours, theirs, seed):
    signals = _signals(seed, grid=seed == 2)
    _assert_agree(*_ours(ours, signals), _rtamt(theirs, signals))


@st.composite
def _formulas(draw, depth: int = 3) -> tuple[str, str]:
    """A random formula in our syntax and in rtamt's, of at most ``depth`` nested
    operators; bounds are drawn in steps, so every window of the horizon can come up."""

    def bounds(max_width: int) -> tuple[str, str]:
        lo = draw(st.integers(0, N))
        hi = draw(st.integers(lo, min(N, lo + max_width)))
        sec = ["T" if k == N else f"{k * DT:.10g}" for k in (lo, hi)]
        return f"[{sec[0]}, {sec[1]}]", f"[{lo * DT_MS}ms:{hi * DT_MS}ms]"

    def leaf() -> tuple[str, str]:
        kind = draw(st.sampled_from(["cmp", "abs", "atom"]))
        if kind == "atom":
            s = draw(st.sampled_from(["p", "q"]))
            return s, s
        s = draw(st.sampled_from(["x", "y"]))
        op = draw(st.sampled_from(["<=", ">=", "<", ">"]))
        c = draw(st.sampled_from(["0", "0.5", "-1.25", "2"]))
        f = f"abs({s}) {op} {c}" if kind == "abs" else f"{s} {op} {c}"
        return f"({f})", f"({f})"

    def node(d: int) -> tuple[str, str]:
        if d == 0:
            return leaf()
        op = draw(st.sampled_from(["leaf", "not", "and", "or", "->", "G", "F", "U"]))
        if op == "leaf":
            return leaf()
        a = node(d - 1)
        if op == "not":
            return f"(not {a[0]})", f"(not {a[1]})"
        if op in ("G", "F"):
            word = "always" if op == "G" else "eventually"
            ours, theirs = bounds(N)
            return f"({word}{ours} {a[0]})", f"({word}{theirs}({a[1]}))"
        b = node(d - 1)
        if op == "U":  # rtamt's until costs O(N w^2): keep its windows short
            ours, theirs = bounds(25)
            return f"({a[0]} until{ours} {b[0]})", f"({a[1]} until{theirs} {b[1]})"
        return f"({a[0]} {op} {b[0]})", f"({a[1]} {op} {b[1]})"

    return node(depth)


@settings(max_examples=40, deadline=None)
@given(_formulas(), st.integers(0, 2**32 - 1), st.booleans())
def test_random_formulas_agree_with_rtamt(formula, seed, grid):
    signals = _signals(seed, grid=grid)
    _assert_agree(*_ours(formula[0], signals), _rtamt(formula[1], signals))


def test_duct_formulas_agree_with_rtamt_under_jit_and_vmap():
    """The brief's three requirements at dt = 10 ms on 4 signal sets of 400 samples
    (T = 4 s), jitted and vmapped, against rtamt sample by sample."""
    n, batch = 400, 4
    rng = np.random.default_rng(7)
    sig = {
        "e_pos": 0.01 + 0.004 * np.cumsum(rng.normal(0, 0.3, (batch, n)), axis=1),
        "wall_clearance": 0.02 + 0.01 * rng.random((batch, n)),
        "saturated": np.repeat(rng.random((batch, n // 20)) < 0.3, 20, axis=1),
        "in_corner": rng.random((batch, n)) < 0.1,
        "corner_exit": rng.random((batch, n)) < 0.02,
    }
    theirs = (
        "always[0ms:4000ms]((wall_clearance >= 0.01))",
        "always[0ms:4000ms]((corner_exit -> eventually[0ms:3000ms](always[0ms:1000ms]((e_pos <= 0.01)))))",
        "not (eventually[0ms:4000ms](always[0ms:500ms](saturated)))",
    )
    for ours, rt in zip(DUCT_FORMULAS, theirs):
        m = stl.compile(ours, DT, n, signals_known=DUCT_KINDS, name="duct")
        rho = np.asarray(jax.jit(jax.vmap(m.rho))(sig))
        for i in range(batch):
            one = {k: v[i] for k, v in sig.items()}
            ref = _rtamt(rt, one, DUCT_KINDS)
            assert rho[i] == ref[0], (ours, i)


def test_pos_max_sugar_bitwise():
    """`always[0, T] (e_pos <= c)` is c - max(e_pos) bit for bit, i.e. minus the margin
    metric - limit of ``pos_max = c`` (ductjax/engine/verdicts.py), eager and jitted."""
    rng = np.random.default_rng(3)
    kinds = {"e_pos": "real"}
    for c in (0.05, 0.01, 0.1 / 3):
        m = stl.compile(f"always[0, T] (e_pos <= {c!r})", DT, 6000, signals_known=kinds)
        for _ in range(5):
            e = np.abs(rng.normal(0, 0.02, 6000))
            want = np.float64(c) - e.max()
            assert float(m.rho({"e_pos": e})) == want
            assert float(jax.jit(m.rho)({"e_pos": e})) == want
            margin = verdicts.margins(
                {"pos_max": np.array([e.max()]), "status": np.array([0])}, (("pos_max", c),)
            )
            assert float(m.rho({"e_pos": e})) == -margin["pos_max"][0]


def test_bounds_in_control_steps():
    """A bound of k dt covers samples lo..hi inclusive; 0.07 s (7.000000000000001 dt) is 7
    steps; T is N steps and covers every sample; a window past the end is cut there."""
    x = np.arange(N, dtype=np.float64)[::-1].copy()  # decreasing: min at the window's end
    sig = {"x": x}
    assert (
        float(stl.compile("always[0, 0.03] (x >= 0)", DT, N, signals_known=KINDS).rho(sig)) == x[3]
    )
    assert (
        float(stl.compile("always[0.02, 0.07] (x >= 0)", DT, N, signals_known=KINDS).rho(sig))
        == x[7]
    )
    assert float(stl.compile("always[0, T] (x >= 0)", DT, N, signals_known=KINDS).rho(sig)) == x[-1]
    trace = stl.compile("always[0, 0.5] (x >= 0)", DT, N, signals_known=KINDS).robustness(sig)
    np.testing.assert_array_equal(trace, [x[min(k + 50, N - 1)] for k in range(N)])
    # T - a is N - a/dt steps
    tail = stl.compile("always[T - 0.5, T] (x >= 0)", DT, N, signals_known=KINDS).tree
    assert (tail.lo, tail.hi) == (N - 50, N)
    # a window wholly past the end: always is +inf, eventually -inf
    late = stl.compile("always[0, T] (eventually[2, 2] (x >= 0))", DT, N, signals_known=KINDS)
    assert float(late.robustness(sig)[N - 1]) == -math.inf
    assert np.all(np.asarray(late.robustness(sig))[N - 200 :] == -math.inf)


def test_windows_match_a_direct_min_and_max():
    """The doubling scheme against a direct O(N w) evaluation, for every width 1..N+1."""
    x = _signals(4)["x"]
    for lo, hi in [(0, 0), (0, 1), (3, 10), (0, 63), (0, 64), (5, 141), (0, N), (N - 1, N)]:
        f = f"always[{lo * DT:.10g}, {hi * DT:.10g}] (x <= 0)"
        got = np.asarray(stl.compile(f, DT, N, signals_known=KINDS).robustness({"x": x}))
        want = [(-x[k + lo : k + hi + 1]).min(initial=math.inf) for k in range(N)]
        np.testing.assert_array_equal(got, want)


def test_strict_comparisons_read_as_non_strict():
    sig = _signals(5)
    for a, b in [("x < 0.5", "x <= 0.5"), ("abs(y) > 1", "abs(y) >= 1")]:
        ra = stl.compile(f"always[0, 1] ({a})", DT, N, signals_known=KINDS).robustness(sig)
        rb = stl.compile(f"always[0, 1] ({b})", DT, N, signals_known=KINDS).robustness(sig)
        np.testing.assert_array_equal(ra, rb)


GRAD_FORMULAS = (
    "always[0, T] (x <= 3)",
    "always[0, T] (p -> eventually[0, 0.3] always[0, 0.1] (x <= 0.5))",
    "(abs(x) <= 4) until[0.1, 0.5] (x >= 1)",
    "eventually[0, 1] (x >= 0.5) and not always[0.5, 2] (abs(x) <= 0.2)",
)


@pytest.mark.parametrize("formula", GRAD_FORMULAS)
def test_gradient_matches_central_differences(formula):
    """d rho / d s for x = s * base, against (rho(s + h) - rho(s - h)) / 2h, at s = 1 on
    continuous random signals (no ties: the min and max do not switch within +-h)."""
    sig = _signals(11)
    base = sig["x"]
    m = stl.compile(formula, DT, N, signals_known=KINDS)

    def rho(s):
        return m.rho({**sig, "x": s * jnp.asarray(base)})

    g = float(jax.grad(rho)(1.0))
    h = 1e-6
    fd = (float(rho(1.0 + h)) - float(rho(1.0 - h))) / (2 * h)
    assert g != 0.0
    assert g == pytest.approx(fd, rel=1e-6, abs=1e-9)
    # the exact robustness is piecewise linear in s: its gradient is one sample's base
    # value (times -1 or +1)
    assert np.min(np.abs(np.abs(base) - abs(g))) < 1e-12


@pytest.mark.parametrize("formula", GRAD_FORMULAS)
def test_smooth_surrogate(formula):
    """The log-sum-exp surrogate tends to the exact rho as the temperature falls, and its
    gradient (finite, also with boolean atoms) matches central differences."""
    sig = _signals(11)
    m = stl.compile(formula, DT, N, signals_known=KINDS)
    exact = float(m.rho(sig))
    errs = [abs(float(m.smooth_rho(sig, temperature=t)) - exact) for t in (1e-1, 1e-3, 1e-5)]
    assert errs[2] < 1e-3 and errs[2] <= errs[0]

    def rho(s):
        return m.smooth_rho({**sig, "x": s * jnp.asarray(sig["x"])}, temperature=0.05)

    g = float(jax.grad(rho)(1.0))
    h = 1e-5
    fd = (float(rho(1.0 + h)) - float(rho(1.0 - h))) / (2 * h)
    assert math.isfinite(g) and g == pytest.approx(fd, rel=1e-5, abs=1e-8)


@pytest.mark.parametrize(
    "formula,column,words",
    [
        ("always[0, T] e_pos", 14, ["'e_pos' is a real-valued signal"]),
        ("saturated >= 0.5", 1, ["'saturated' is a boolean signal"]),
        ("abs(saturated) <= 1", 5, ["boolean"]),
        ("e_po <= 1", 1, ["unknown signal 'e_po'", "corner_exit, e_pos, in_corner"]),
        ("always[0, 0.005] (e_pos <= 1)", 11, ["whole number of control periods"]),
        ("always[0, 2.5] (e_pos <= 1)", 11, ["within the horizon T = 2.4 s"]),
        ("eventually[2, 1] (e_pos <= 1)", 12, ["lower bound <= the upper bound"]),
        ("always (e_pos <= 1)", 8, ["expected '['"]),
        ("e_pos <= ", 10, ["expected a number", "end of the formula"]),
        ("e_pos <= 1 and", 15, ["expected", "a signal name"]),
        ("e_pos # 1", 7, ["a comparison"]),
        ("saturated until[0, 1] in_corner until[0, 1] corner_exit", 33, ["found 'until'"]),
        ("always[0, -1] saturated", 11, ["expected 'T' or a number"]),
        ("always[T - 3, T] saturated", 8, ["expected a bound >= 0", "3 s before the start"]),
        ("always[0, T - 0.015] saturated", 15, ["whole number of control periods"]),
    ],
)
def test_bad_formulas_are_refused_in_one_line(formula, column, words):
    with pytest.raises(stl.FormulaError) as info:
        stl.compile(formula, DT, N, signals_known=DUCT_KINDS, name="stay_in_duct")
    msg = str(info.value)
    assert msg.startswith(f"[requirements.stay_in_duct] formula, column {column}: "), msg
    assert "\n" not in msg and isinstance(info.value, ValueError)
    for w in words:
        assert w in msg, msg


def test_precedence():
    """`->` is loosest and right-associative, then or, and, until; not, always and
    eventually bind tightest."""
    tree = stl.compile("not p and q or p -> q -> p", DT, N, signals_known=KINDS).tree
    p, q = stl.Atom("p"), stl.Atom("q")
    assert tree == stl.Implies(stl.Or(stl.And(stl.Not(p), q), p), stl.Implies(q, p))
    tree = stl.compile("always[0, 1] p until[0, 1] q and p", DT, N, signals_known=KINDS).tree
    assert tree == stl.And(stl.Until(0, 100, stl.Always(0, 100, p), q), p)


def test_speed_shapes_compile_for_the_duct_formulas():
    """The three duct requirements compile, jit and vmap at the study's N = 6000 (shape
    check only; the timing is in docs/model.md)."""
    n = 6000
    for f in DUCT_FORMULAS:
        m = stl.compile(f, DT, n, signals_known=DUCT_KINDS)
        sig = {
            k: jnp.zeros((2, n), bool if v == "bool" else jnp.float64)
            for k, v in DUCT_KINDS.items()
        }
        out = jax.jit(jax.vmap(m.rho))(sig)
        assert out.shape == (2,) and out.dtype == jnp.float64
