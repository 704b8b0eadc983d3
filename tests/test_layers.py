"""The import graph in layers (docs/architecture.md): each module imports only modules of its
own layer or of the layers below it, whether at the top of the file or inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ductjax"

#: bottom to top: one folder of ductjax/ per layer; a module may import its own layer and the
#: layers listed before it
LAYERS: tuple[str, ...] = ("base", "model", "engine", "store", "analysis", "figures", "commands")

#: within a folder, modules that no other module of it imports
ABOVE_THEIR_FOLDER: dict[str, tuple[str, ...]] = {
    "model": ("config",),  # the study file, which declares a model; no model part reads it
    "analysis": ("study",),  # the Monte Carlo study; the analyses call the engine, not it
}


def _layer_of(module: str) -> int:
    top = "commands" if module == "__main__" else module.split(".")[0]
    if top in LAYERS:
        return LAYERS.index(top)
    raise AssertionError(
        f"ductjax.{module} is in no layer folder of ductjax/ (tests/test_layers.py)"
    )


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
                base = node.module.removeprefix("ductjax.")
                package = PACKAGE.joinpath(*base.split("."))
                for a in node.names:  # `from ductjax.model import plant` imports model.plant
                    sub = package / a.name
                    is_module = sub.with_suffix(".py").exists() or (sub / "__init__.py").exists()
                    out.add(f"{base}.{a.name}" if package.is_dir() and is_module else base)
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
    for imported in sorted(_imports(path)):
        theirs = _layer_of(imported)
        assert theirs <= mine, (
            f"ductjax.{module} ({LAYERS[mine]}) imports ductjax.{imported} ({LAYERS[theirs]})"
        )


def _in_folder(module: str, folder: str, names: tuple[str, ...]) -> bool:
    return any(module == f"{folder}.{n}" or module.startswith(f"{folder}.{n}.") for n in names)


def test_the_order_inside_a_folder():
    """No part of the model reads the study file; no analysis runs the study."""
    graph = {m: _imports(p) - {m} for m, p in _modules()}
    for folder, high in ABOVE_THEIR_FOLDER.items():
        for m, imported in graph.items():
            if m.startswith(f"{folder}.") and not _in_folder(m, folder, high):
                bad = [i for i in imported if _in_folder(i, folder, high)]
                assert not bad, f"ductjax.{m} imports {bad}"


def test_every_module_sits_in_a_layer_folder():
    """ductjax/ holds the layer folders, its own __init__ (the public API) and __main__."""
    loose = sorted(
        p.name for p in PACKAGE.glob("*.py") if p.name not in ("__init__.py", "__main__.py")
    )
    assert loose == [], loose
    assert sorted(
        p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"
    ) == sorted(LAYERS)


def test_the_checker_sees_a_violation(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from ductjax.figures.report import write_report\n")
    assert "figures.report" in _imports(bad)
    assert _layer_of("figures.report") > _layer_of("analysis.sensitivity")


def test_the_atomic_replace_and_the_lock_import_no_ductjax_module():
    """The bottom of the stack: cache, journal, store and report all use it."""
    assert _imports(PACKAGE / "base" / "atomic.py") == set()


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
    engine, results = LAYERS.index("engine"), LAYERS.index("store")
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
