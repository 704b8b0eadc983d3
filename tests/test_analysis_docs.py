"""Every ```python snippet of docs/analysis.md runs, in order, in one namespace.

So the worked example cannot drift from the code it documents: a renamed column, a changed
dimension or a figure that no longer draws fails here.
"""

import importlib.util
import re
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "analysis.md"
MISSING = [m for m in ("pandas", "xarray") if importlib.util.find_spec(m) is None]


def snippets(text: str) -> list[str]:
    """The bodies of the ```python fenced blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.MULTILINE | re.DOTALL)


def test_snippets_are_found():
    text = "x\n```python\na = 1\n```\n```text\nno\n```\n```python\nb = 2\n```\n"
    assert snippets(text) == ["a = 1\n", "b = 2\n"]
    assert len(snippets(DOC.read_text())) >= 3


@pytest.mark.skipif(bool(MISSING), reason=f"the 'analysis' extra is not installed: {MISSING}")
def test_every_snippet_runs(tmp_path, monkeypatch, committed):
    import matplotlib

    matplotlib.use("Agg")
    # the snippets name the committed results by relative path: run them where those paths
    # are the committed files, not the working tree's (which the README's commands rewrite)
    for rel in sorted(set(re.findall(r"results/[\w./-]+\.h5", DOC.read_text()))):
        committed(rel)
    monkeypatch.chdir(committed.root)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # files they write go to tmp
    namespace: dict = {"__name__": "docs_analysis"}
    for i, code in enumerate(snippets(DOC.read_text())):
        try:
            exec(compile(code, f"{DOC.name}[snippet {i}]", "exec"), namespace)  # noqa: S102
        except Exception as exc:
            raise AssertionError(f"{DOC.name}: snippet {i} fails:\n{code}") from exc
    png = tmp_path / "e_pos_quantiles.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000  # a drawn figure, not an empty canvas
