"""docs/study-file.md is what studies/make_study_docs.py writes, and it documents every
section and key that the study-file parser accepts. The accepted keys are asked of the parser
itself (ductjax.model.config.load_study names them in its "unknown key (allowed: ...)" errors), not
of the generator, so a key added to the parser without documentation fails here."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from ductjax.model.config import StudyError, load_study

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "study-file.md"
UNKNOWN = "zz_not_a_key"


def _generator():
    spec = importlib.util.spec_from_file_location(
        "make_study_docs", ROOT / "studies" / "make_study_docs.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _refusal(study: dict) -> str:
    with pytest.raises(StudyError) as exc:
        load_study(study, import_controllers=False)
    return str(exc.value)


def _listed(message: str, word: str = "allowed") -> list[str]:
    """The names of a parser error's "(allowed: a, b, c)" list."""
    m = re.search(rf"\({word}:? ([^)]*)\)", message)
    assert m, f"no '({word}: ...)' list in {message!r}"
    return [
        n.strip().strip("'\"")
        for n in re.split(r"[,;]| or ", m.group(1).replace("a metric", ""))
        if n.strip() and not n.strip().startswith("a table")  # [requirements.<name>], below
    ]


def accepted() -> dict[str, list[str]]:
    """Heading of the doc's section -> every key the parser accepts there."""
    sections = _listed(_refusal({UNKNOWN: {}}))
    out: dict[str, list[str]] = {}
    for s in sections:
        if s in ("reference", "uncertainty", "requirements"):
            continue
        out[f"[{s}]"] = _listed(_refusal({s: {UNKNOWN: 1.0}}))
    out["[study]"].append("stop_when")  # parsed apart from the other [study] keys
    out["[study]"] += ["metric", "ci_halfwidth", "requirement", "p_fail_upper"]
    kinds = _listed(_refusal({"reference": {"kind": UNKNOWN}}))
    out["[reference]"] = ["kind"] + [f'"{k}"' for k in kinds]
    for k in kinds:
        out[f'kind = "{k}"'] = _listed(_refusal({"reference": {"kind": k, UNKNOWN: 1.0}}))
    out["[uncertainty]"] = _listed(_refusal({"uncertainty": {UNKNOWN: {"uniform": [0, 1]}}}))
    out["[uncertainty]"] += _listed(
        _refusal({"uncertainty": {"mu_y": {UNKNOWN: [0.0, 1.0]}}}), "use"
    )
    out["[requirements]"] = _listed(_refusal({"requirements": {UNKNOWN: 1.0}}))
    out["[requirements]"] += ["[requirements.<name>]", "formula"]
    out["[gains]"].append("[gains.<controller name>]")
    return out


def missing(doc: str) -> list[str]:
    """Each accepted section or key that ``doc`` does not name in its section."""
    parts = {}
    for part in re.split(r"^(?=#{2,3} )", doc, flags=re.M):
        head = part.splitlines()[0] if part.startswith("#") else ""
        parts[head.lstrip("#").strip().strip("`")] = part
    out = []
    for section, keys in accepted().items():
        body = parts.get(section)
        if body is None:
            out.append(f"{section}: no section")
            continue
        # a key is named in backticks (a table row) or written as in a study file ("k = ")
        out += [
            f"{section} {k}"
            for k in keys
            if f"`{k}`" not in body and not re.search(rf"(?<![\w.]){re.escape(k)} = ", body)
        ]
    return out


def test_the_study_file_doc_is_what_the_generator_writes():
    assert DOC.read_text(encoding="utf-8") == _generator().render(), (
        "docs/study-file.md is out of date: run python studies/make_study_docs.py"
    )


def test_every_key_the_parser_accepts_is_documented():
    assert missing(DOC.read_text(encoding="utf-8")) == []


def test_the_check_finds_an_undocumented_key_and_section():
    doc = DOC.read_text(encoding="utf-8")
    assert len(accepted()["[study]"]) > 10 and len(accepted()['kind = "duct_route"']) == 5
    no_seed = "\n".join(line for line in doc.splitlines() if not line.startswith("| `seed`"))
    assert "[study] seed" in missing(no_seed) and "[rare] seed" in missing(no_seed)
    no_rare = doc.split("## `[rare]`")[0]
    assert "[rare]: no section" in missing(no_rare)


def test_the_generator_refuses_a_key_without_a_note(monkeypatch):
    gen = _generator()
    monkeypatch.delitem(gen.NOTES, ("time", "substeps"))
    with pytest.raises(SystemExit, match=r"\[time\] substeps"):
        gen.render()
