"""The import graph in layers (docs/architecture.md): each module imports only modules of its
own layer or of the layers below it, whether at the top of the file or inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ductjax"

#: bottom to top; a module may import its own layer and the layers listed before it
LAYERS: dict[str, tuple[str, ...]] = {
    "model": (
        "params",
        "distributions",
        "trig",
        "plant",
        "reference",
        "tracking",
        "sensor",
        "disturbance",
        "metrics",
        "rollout",
        "controllers",
        "stats",
        "progress",
        "cache",
        "programs",
        "jaxsetup",
        "stl",
        "signals",
    ),
    "study file": ("config",),
    "engine": ("montecarlo", "autodiff", "qmc", "distributed", "budget", "verdicts", "_peers"),
    "results file": ("store", "journal"),
    "analysis": ("sensitivity", "tuning", "gsa", "worstcase", "margin", "rare", "bench"),
    "study": ("study",),
    "figures": ("plots", "report"),
    "commands": ("commands", "__main__"),
}
#: a lazy import inside a function that is allowed across layers, with the reason
EXCEPTIONS = {
    # the atomic replace of a cache entry is the results file's helper (one for the project)
    ("cache", "store"),
    # ductjax.__version__ for the provenance attributes
    ("store", "ductjax"),
}


def _layer_of(module: str) -> int:
    top = module.split(".")[0]
    for i, names in enumerate(LAYERS.values()):
        if top in names:
            return i
    raise AssertionError(f"ductjax.{module} is in no layer of tests/test_layers.py")


def _imports(path: Path) -> set[str]:
    """The ductjax modules (relative names) that ``path`` imports anywhere in it."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "ductjax":
                out |= {a.name for a in node.names if a.name != "__version__"}
                if any(a.name == "__version__" for a in node.names):
                    out.add("ductjax")
            elif node.module.startswith("ductjax."):
                out.add(node.module.removeprefix("ductjax."))
        elif isinstance(node, ast.Import):
            out |= {
                a.name.removeprefix("ductjax.") for a in node.names if a.name.startswith("ductjax.")
            }
    return out


def _modules() -> list[tuple[str, Path]]:
    out = []
    for p in sorted(PACKAGE.rglob("*.py")):
        rel = p.relative_to(PACKAGE).with_suffix("")
        if rel.name == "__init__" and rel.parent == Path("."):
            continue  # the package's public API re-exports from every layer
        out.append((".".join(rel.parts if rel.name != "__init__" else rel.parent.parts), p))
    return out


@pytest.mark.parametrize("module,path", _modules(), ids=[m for m, _ in _modules()])
def test_module_imports_only_its_layer_and_below(module, path):
    mine = _layer_of(module)
    names = list(LAYERS)
    for imported in sorted(_imports(path)):
        if imported == "ductjax" or (module.split(".")[0], imported.split(".")[0]) in EXCEPTIONS:
            continue
        theirs = _layer_of(imported)
        assert theirs <= mine, (
            f"ductjax.{module} ({names[mine]}) imports ductjax.{imported} ({names[theirs]})"
        )


def test_the_checker_sees_a_violation(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from ductjax.report import write_report\n")
    assert "report" in _imports(bad)
    assert _layer_of("report") > _layer_of("sensitivity")
