"""docs/architecture.md's "Where a new piece goes" gives, for each kind of addition, how many
files it touches and the test that makes one so: each named test exists."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the additions and the number of files each touches, as the section must state them
FILES = {"A controller": "one file", "A distribution": "one file", "A metric": "one file"}
FILES["An analysis"] = "two files"


def _section() -> str:
    text = (ROOT / "docs" / "architecture.md").read_text()
    start = text.index("## Where a new piece goes")
    return text[start : text.index("\n## ", start + 1)]


def test_each_addition_states_its_file_count_and_a_test_that_exists():
    section = _section()
    bullets = re.split(r"\n- ", section)
    for what, count in FILES.items():
        (bullet,) = [b for b in bullets if b.startswith(f"**{what}: {count}.**")]
        named = re.findall(r"`(tests/[\w/]+\.py)::(\w+)`", bullet)
        assert named, f"{what}: no test named"
        for path, name in named:
            tree = ast.parse((ROOT / path).read_text())
            defs = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
            assert name in defs, f"{what}: {path}::{name} does not exist"
