"""The README's command table agrees with the command line: a row per command that
``ductjax --help`` lists, and in each row exactly the flags of ``ductjax <command> --help``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FLAG = re.compile(r"(?<![\w-])--?[A-Za-z][\w-]*")


def _help(capsys, *args: str) -> str:
    """What ``ductjax *args --help`` prints (the command's own ``main``, in this process)."""
    from ductjax.commands import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([*args, "--help"])
    assert exc.value.code in (0, None)
    return capsys.readouterr().out


def commands(top_help: str) -> list[str]:
    """The commands of ``ductjax --help`` (argparse lists each indented by four spaces)."""
    return re.findall(r"^    ([a-z][a-z-]*)(?=\s|$)", top_help, flags=re.M)


def help_flags(text: str) -> set[str]:
    """The flags of one command's ``--help``: the option lines (indented by two spaces, before
    the two-space gap of their help text); -h/--help left out."""
    flags: set[str] = set()
    for line in text.splitlines():
        if re.match(r"^  -", line):
            flags |= set(FLAG.findall(re.split(r"\s{2,}", line.strip())[0]))
    return flags - {"-h", "--help"}


def table_rows(readme: str) -> dict[str, set[str]]:
    """Command -> the flags of its row in the README's command table (the rows whose first
    cell is `ductjax <command> ...`)."""
    rows = {}
    for line in readme.splitlines():
        m = re.match(r"^\| `ductjax ([a-z][a-z-]*)([^`]*)` \|", line)
        if m:
            rows[m.group(1)] = set(FLAG.findall(m.group(2)))
    return rows


def disagreements(readme: str, helps: dict[str, str]) -> list[str]:
    rows = table_rows(readme)
    out = [f"{c}: no row in the README's table" for c in helps if c not in rows]
    out += [f"{c}: a row for a command that does not exist" for c in rows if c not in helps]
    for c, text in helps.items():
        if c in rows:
            flags = help_flags(text)
            out += [f"{c}: {f} is in --help, not in the table" for f in sorted(flags - rows[c])]
            out += [f"{c}: {f} is in the table, not in --help" for f in sorted(rows[c] - flags)]
    return out


def test_the_checker_finds_a_missing_and_an_extra_flag():
    helps = {
        "run": "usage: ...\n\noptions:\n  -h, --help  show\n  -q, --quiet  quiet\n"
        "  --out OUT    results file;\n               see --overwrite\n",
        "bench": "options:\n  --batch BATCH  trajectories\n",
    }
    readme = "| `ductjax run STUDY.toml [--out FILE.h5] [--force]` | x |\n"
    assert disagreements(readme, helps) == [
        "bench: no row in the README's table",
        "run: --quiet is in --help, not in the table",
        "run: -q is in --help, not in the table",
        "run: --force is in the table, not in --help",
    ]


def test_the_readme_command_table_agrees_with_every_help(capsys):
    names = commands(_help(capsys))
    assert len(names) >= 10, names
    helps = {c: _help(capsys, c) for c in names}
    assert disagreements(README.read_text(encoding="utf-8"), helps) == []
