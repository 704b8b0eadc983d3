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
        "atomic",
        "cache",
        "programs",
        "jaxsetup",
        "stl",
        "signals",
    ),
    "study file": ("config",),
    "engine": (
        "montecarlo",
        "autodiff",
        "qmc",
        "distributed",
        "budget",
        "verdicts",
        "violations",
        "_peers",
    ),
    "results file": ("store", "journal"),
    "analysis": ("sensitivity", "tuning", "gsa", "worstcase", "margin", "rare", "bench"),
    "study": ("study",),
    "figures": ("plots", "views", "report"),
    "commands": ("commands", "__main__"),
}


def _layer_of(module: str) -> int:
    top = module.split(".")[0]
    for i, names in enumerate(LAYERS.values()):
        if top in names:
            return i
    raise AssertionError(f"ductjax.{module} is in no layer of tests/test_layers.py")


def _imports(path: Path) -> set[str]:
    """The ductjax modules (relative names) that ``path`` imports anywhere in it.

    ``from ductjax import __version__`` is none: it reads an attribute of the package, which
    Python has imported before any of its modules."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "ductjax":
                out |= {a.name for a in node.names if a.name != "__version__"}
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
        theirs = _layer_of(imported)
        assert theirs <= mine, (
            f"ductjax.{module} ({names[mine]}) imports ductjax.{imported} ({names[theirs]})"
        )


def test_the_checker_sees_a_violation(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from ductjax.figures.report import write_report\n")
    assert "report" in _imports(bad)
    assert _layer_of("report") > _layer_of("sensitivity")


def test_the_atomic_replace_and_the_lock_import_no_ductjax_module():
    """The bottom of the stack: cache, journal, store and report all use it."""
    assert _imports(PACKAGE / "atomic.py") == set()


def test_h5py_is_imported_only_by_the_store():
    """Every HDF5 read and write goes through ductjax/store/ (the journal's units too)."""
    users = set()
    for module, path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            if any(n.split(".")[0] == "h5py" for n in names):
                users.add(module)
    assert users and all(m.split(".")[0] == "store" for m in users), sorted(users)


def test_the_store_runs_no_engine():
    """The results file reads and writes; it is given what the engine computes (the draws of
    ensure_study_file), so it imports no module of the engine's layer: only the results file's
    own and those below the engine."""
    engine, results = list(LAYERS).index("engine"), list(LAYERS).index("results file")
    for module, path in _modules():
        if _layer_of(module) == results:
            for imported in _imports(path):
                assert _layer_of(imported) in (*range(engine), results), (
                    f"ductjax.{module} imports ductjax.{imported}"
                )


def import_graph(width: int = 100) -> str:
    """The import graph in layers, as docs/architecture.md shows it: each module (those with
    the same imports on one line) and the ductjax modules it imports.
    ``python tests/test_layers.py`` prints it."""
    import textwrap

    graph = {m: sorted(_imports(p) - {m}) for m, p in _modules()}
    lines = []
    for i, layer in enumerate(LAYERS):
        same: dict[tuple[str, ...], list[str]] = {}
        for m, imported in graph.items():
            if _layer_of(m) == i:
                same.setdefault(tuple(imported), []).append(m)
        for imported, mods in sorted(same.items(), key=lambda kv: kv[1]):
            head = f"{layer if not lines or lines[-1][0] != layer else '':14s}"
            text = f"{', '.join(mods)}: {', '.join(imported) or 'nothing'}"
            lines.append(
                (layer, textwrap.fill(text, width, initial_indent=head, subsequent_indent=" " * 18))
            )
    return "\n".join(line for _, line in lines)


if __name__ == "__main__":
    print(import_graph())
