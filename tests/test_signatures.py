"""Options past the third parameter are keyword-only in every public function and method of
ductjax (docs/architecture.md), so that a call reads by name and a new option never shifts an
old one. Checked on the source with ``ast``, so a function added later is checked too."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ductjax"

#: the most positional parameters a public function may take (self/cls not counted)
MAX_POSITIONAL = 3

#: (module, qualified name) -> the positional parameters it may take instead. Only JAX-traced
#: functions whose positional order is a jit/vmap contract belong here.
EXCEPTIONS: dict[tuple[str, str], int] = {
    # The one-trajectory body that batch_rollout vmaps: plant, controller, controller
    # parameters, path, key and grid are the trajectory (docs/model.md §4-5), passed in the
    # order the vmapped closure and the tests' jitted lambdas pass them; its options
    # (observe, unroll, sensor, checkpoint, monitors) are keyword-only.
    ("model.rollout", "rollout"): 6,
    # One segment of the forward program (a run-time number of control steps from a carry):
    # the trajectory as for rollout, then the carry and the segment's start and length, the
    # argument order that batch_segment vmaps and the executable store lowers.
    ("model.rollout", "rollout_segment"): 8,
    # Jitted as montecarlo._batch_jit and lowered by programs.executable as
    # ``jitted(*args, **static)``: (plants, cparams, path, disturbance_keys, sensor) is the
    # compiled program's argument tuple, the order the executable store and every caller's
    # ``args`` share; the static options are keyword-only.
    ("engine.montecarlo", "batch_rollout"): 5,
    # The same for the segment program (montecarlo._evaluate_many): its eight arguments are
    # the compiled program's argument tuple.
    ("engine.montecarlo", "batch_segment"): 8,
}


def _public_modules() -> list[tuple[str, Path]]:
    """(dotted name below ductjax, path) of every module that is not private: no part of its
    path starts with ``_`` (``__init__``/``__main__`` aside). ``ductjax.engine._peers`` is private:
    its ports are numba/NumPy/SciPy kernels outside the public API."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if any(p.startswith("_") and p not in ("__init__", "__main__") for p in parts):
            continue
        names = [p for p in parts if p not in ("__init__", "__main__")] or ["__init__"]
        out.append((".".join(names), path))
    return out


def _public_functions(tree: ast.Module) -> list[tuple[str, ast.FunctionDef | ast.AsyncFunctionDef]]:
    """(qualified name, node) of the module's public functions and of its public classes'
    public methods (nested functions are no API)."""
    out = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if not node.name.startswith("_"):
                out.append((node.name, node))
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            for m in node.body:
                if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    if not m.name.startswith("_"):
                        out.append((f"{node.name}.{m.name}", m))
    return out


def _positional(node: ast.FunctionDef | ast.AsyncFunctionDef, in_class: bool) -> list[str]:
    """The names of the parameters a caller may pass by position, without a method's self
    or cls. A ``*args`` (like items, e.g. ``cache.key_of(*parts)``) is no option list."""
    names = [a.arg for a in node.args.posonlyargs + node.args.args]
    static = any(isinstance(d, ast.Name) and d.id == "staticmethod" for d in node.decorator_list)
    if in_class and not static and names[:1] in (["self"], ["cls"]):
        names = names[1:]
    return names


def _offenders(source: str, module: str) -> list[str]:
    found = []
    for qual, node in _public_functions(ast.parse(source)):
        names = _positional(node, "." in qual)
        allowed = EXCEPTIONS.get((module, qual), MAX_POSITIONAL)
        if len(names) > allowed:
            found.append(f"ductjax.{module}.{qual}({', '.join(names)}) line {node.lineno}")
    return found


def test_public_functions_take_at_most_three_positional_parameters():
    found = [o for module, path in _public_modules() for o in _offenders(path.read_text(), module)]
    assert not found, (
        "options past the third parameter must be keyword-only (add `*`):\n" + "\n".join(found)
    )


def test_every_exception_names_a_function_that_needs_it():
    """A stale exception (renamed function, or one that no longer needs it) is removed."""
    trees = {m: ast.parse(p.read_text()) for m, p in _public_modules()}
    for (module, qual), allowed in EXCEPTIONS.items():
        funcs = dict(_public_functions(trees[module]))
        assert qual in funcs, f"ductjax.{module}.{qual} is gone: drop its exception"
        n = len(_positional(funcs[qual], "." in qual))
        assert MAX_POSITIONAL < n == allowed, (module, qual, n)


def test_the_check_sees_the_forms_it_must_refuse():
    """The checker itself: a 4th positional option, a positional-only 4th, a method's 4th after
    self and a static method's 4th are found; keyword-only options, self/cls, ``*args``,
    private names and nested functions are not."""
    bad = """
def f(a, b, c, d=1): pass
def g(a, b, c, /, d): pass
def h(a, b, c, d, *rest): pass
def v(a, *rest, k=1): pass
class C:
    def m(self, a, b, c, d): pass
    @staticmethod
    def s(a, b, c, d): pass
"""
    good = """
def f(a, b, c, *, d=1, e=2): pass
def _private(a, b, c, d): pass
def outer(a):
    def inner(a, b, c, d, e): pass
class C:
    def m(self, a, b, c, *, d): pass
    @classmethod
    def k(cls, a, b, c): pass
class _Hidden:
    def m(self, a, b, c, d): pass
"""
    assert [o.split("(")[0] for o in _offenders(bad, "x")] == [
        "ductjax.x.f",
        "ductjax.x.g",
        "ductjax.x.h",
        "ductjax.x.C.m",
        "ductjax.x.C.s",
    ]
    assert _offenders(good, "x") == []
