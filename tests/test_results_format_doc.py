"""docs/results-format.md names every group, dataset and attribute that a results file holds:
each committed results file, and a small file written by every command, is walked with h5py
and each name is looked up in the doc's section of its top-level group."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import h5py
import pytest

from ductjax.model.metrics import METRIC_NAMES
from ductjax.model.params import PARAMETERS
from ductjax.model.rollout import SIGNAL_NAMES

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "results-format.md"

#: the placeholders the doc writes for a name that varies with the study, by family
PLACEHOLDERS = {
    "controller": ("<controller>", "<c>", "<other controller>"),
    "parameter": ("<parameter>", "<p>", "<name>"),
    "metric": ("<metric>", "<m>", "<req>"),
    "signal": ("<signal>",),
}


def sections(text: str) -> dict[str, str]:
    """The doc's ``## `` sections, heading -> body (the heading included)."""
    out: dict[str, str] = {}
    for part in re.split(r"^(?=## )", text, flags=re.M):
        if part.startswith("## "):
            out[part.splitlines()[0][3:].strip()] = part
    return out


#: the names of a file's requirements (its metrics' limits and its formulas), set per file
_REQUIREMENTS: set[str] = set()


def _family(name: str, controllers: set[str]) -> str | None:
    if name in controllers:
        return "controller"
    if name in _REQUIREMENTS:  # a formula's name, chosen in the study file like a metric's
        return "metric"
    if name in PARAMETERS:
        return "parameter"
    if name in METRIC_NAMES:
        return "metric"
    if name in SIGNAL_NAMES:
        return "signal"
    return None


def _named(name: str, text: str, controllers: set[str]) -> bool:
    """Whether ``text`` names ``name``: as a whole word, or by its family's placeholder."""
    if re.search(rf"(?<![\w<]){re.escape(name)}(?![\w>])", text):
        return True
    family = _family(name, controllers)
    return family is not None and any(p in text for p in PLACEHOLDERS[family])


def undocumented(path: Path, doc: str) -> list[str]:
    """Every name in results file ``path`` that its section of ``doc`` does not name, as
    "/group/...: name" lines."""
    secs = sections(doc)
    root_doc = next(body for head, body in secs.items() if head == "Root attributes")
    missing = []
    with h5py.File(path, "r") as f:
        controllers = {str(c) for c in f.attrs.get("controllers", [])}
        _REQUIREMENTS.clear()
        if "requirements" in f:
            _REQUIREMENTS.update(str(r) for r in f["requirements"].attrs.get("requirements", []))
        missing += [
            f"/ (root attribute): {a}" for a in f.attrs if not _named(a, root_doc, controllers)
        ]

        def visit(name: str, obj) -> None:
            top = name.split("/")[0]
            # the sections whose heading names the group: "/summary/<controller>/<metric>",
            # "/worst_case and /margin", ...
            here = "".join(
                body for head, body in secs.items() if re.search(rf"/{top}(?![\w])", head)
            )
            if not here:
                missing.append(f"/{name}: no section for /{top}")
                return
            leaf = name.split("/")[-1]
            if not _named(leaf, here, controllers):
                missing.append(f"/{name}: {leaf}")
            missing.extend(
                f"/{name} (attribute): {a}" for a in obj.attrs if not _named(a, here, controllers)
            )

        f.visititems(visit)
    return missing


def _committed_files() -> list[str]:
    r = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "results/**.h5", "results/*.h5"],
        capture_output=True,
        text=True,
    )
    files = sorted(set(r.stdout.split())) if r.returncode == 0 else []
    return files or sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob("results/**/*.h5"))


def test_the_checker_finds_an_unnamed_name(tmp_path):
    """An attribute, a dataset and a group the doc does not name are each reported; the
    names a doc gives, literally or by placeholder, are not."""
    doc = (
        "## Root attributes\n`schema`, `controllers`\n## /metrics/<controller>/<metric>\n`units`\n"
    )
    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "x"
        f.attrs["controllers"] = ["backstepping"]
        f.attrs["surprise"] = 1
        f.create_dataset("metrics/backstepping/pos_rms", data=[1.0]).attrs["units"] = "m"
        f["metrics/backstepping/pos_rms"].attrs["colour"] = "red"
        f.create_dataset("metrics/backstepping/novel", data=[1.0])
        f.create_group("elsewhere")
    assert sorted(undocumented(path, doc)) == sorted(
        [
            "/ (root attribute): surprise",
            "/metrics/backstepping/pos_rms (attribute): colour",
            "/metrics/backstepping/novel: novel",
            "/elsewhere: no section for /elsewhere",
        ]
    )


@pytest.mark.parametrize("rel", _committed_files())
def test_every_name_of_a_committed_results_file_is_documented(rel, committed):
    assert undocumented(committed(rel), DOC.read_text(encoding="utf-8")) == []


#: A study small enough for every command in seconds: two controllers, requirements (so that
#: verify, margin and rare have work), and a stop_when that stops it after its first chunk
#: (the stopped study's root attributes).
SMALL_STUDY = """
[study]
name = "small"
n_samples = 16
chunk_size = 8
trace_samples = 1
stop_when = { metric = "pos_rms", ci_halfwidth = 1.0 }
[time]
horizon = 0.6
[uncertainty]
mu_y = { uniform = [0.4, 0.6] }
cm_offset = { uniform = [-0.01, 0.01] }
[requirements]
pos_max = 0.002
[sensitivity]
fd_samples = 2
[tuning]
steps = 1
n_train = 4
n_heldout = 4
[worst_case]
n_starts = 2
steps = 1
n_disturbances = 1
margin_starts = 1
margin_steps = 1
[rare]
n_per_level = 20
max_levels = 2
"""


@pytest.mark.slow
def test_every_name_that_a_command_writes_is_documented(tmp_path, monkeypatch, capsys):
    from ductjax.commands import main

    monkeypatch.chdir(tmp_path)  # the results go to results/<name>/ here
    (tmp_path / "small.toml").write_text(SMALL_STUDY)
    sobol = SMALL_STUDY.replace('name = "small"', 'name = "sobol"\nsampling = "sobol"')
    (tmp_path / "sobol.toml").write_text(sobol.replace("stop_when", "# stop_when"))
    for argv in (
        ["simulate", "small.toml"],
        ["run", "small.toml", "--no-report", "-q"],
        ["verify", "small.toml"],
        ["sensitivity", "small.toml", "-q"],
        ["tune", "small.toml", "-q"],
        ["gsa", "small.toml", "--n-base", "2", "-q"],
        ["worst-case", "small.toml", "-q"],
        ["margin", "small.toml", "--parameters", "1", "-q"],
        ["rare", "small.toml", "-q"],
        ["run", "sobol.toml", "--no-report", "-q"],
    ):
        assert main(argv) == 0, (argv, capsys.readouterr().err[-2000:])
    doc = DOC.read_text(encoding="utf-8")
    small = tmp_path / "results" / "small" / "small.h5"
    with h5py.File(small) as f:  # the file holds what the commands write, stop attributes too
        assert {"nominal", "requirements", "sensitivity", "tuning", "gsa", "rare"} <= set(f)
        assert {"worst_case", "margin", "stop_reason", "n_samples_cap"} <= set(f) | set(f.attrs)
    assert undocumented(small, doc) == []
    assert undocumented(tmp_path / "results" / "sobol" / "sobol.h5", doc) == []
