"""A new analysis is two files (docs/architecture.md, "Where a new piece goes"): a module that
computes and a module in ``ductjax/commands/`` that declares its command and its view. Here
both are written into a temporary folder (the second put on the commands package's path), and
the command line, the one writer and the report take the analysis with no other edit."""

from __future__ import annotations

import shutil
import sys
import textwrap

import h5py
import numpy as np
import pytest

from ductjax import commands
from ductjax.figures import views

# the smallest committed study of two controllers: its report draws a handful of figures
STUDY = "studies/paper_nominal_mc.toml"
FILE = "results/paper_nominal_mc/paper_nominal_mc.h5"

#: the analysis: the q-quantile of a metric over the Monte Carlo samples of each controller
ANALYSIS = '''
import numpy as np


def quantiles(results, metric, q):
    """controller -> the q-quantile of ``metric`` over the samples whose status is ok."""
    out = {}
    for c, ms in results.metrics.items():
        ok = ms["status"] == 0
        out[c] = float(np.quantile(ms[metric][ok], q))
    return out
'''

#: the command and its view, as a user would write ductjax/commands/quantile.py
COMMAND = '''
"""``ductjax quantile STUDY.toml``: the 90% quantile of pos_max per controller."""

from pathlib import Path

from ductjax.figures import views
from ductjax.commands._shared import run_analysis
from ductjax.base.progress import add_quiet_argument

HELP = "the 90% quantile of pos_max of each controller's Monte Carlo samples"


def add_arguments(p):
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", type=Path, help="results file (FILE.h5)")
    add_quiet_argument(p)


def _compute(run):
    from quantile_analysis import quantiles

    q = quantiles(run.job.results(), "pos_max", 0.9)
    return {c: {"attrs": {"pos_max_p90": v}} for c, v in q.items()}, q


def main(args):
    return run_analysis(
        args, group="quantile", compute=_compute, format=lambda q, _: f"p90 {q}"
    )


def _section(tree, results, figures):
    rows = "".join(
        f"<tr><td>{c}</td><td>{1e3 * t['attrs']['pos_max_p90']:.1f}</td></tr>"
        for c, t in tree.items()
        if c != "attrs"  # the group's own attributes
    )
    return f"<h2>pos_max quantile</h2><table><tr><th>controller</th><th>p90 [mm]</th></tr>{rows}</table>"


views.register(views.View(name="quantile", title="pos_max quantile", section=_section), replace=True)
'''


@pytest.fixture
def two_files(tmp_path, monkeypatch):
    (tmp_path / "lib").mkdir()
    (tmp_path / "cmds").mkdir()
    (tmp_path / "lib" / "quantile_analysis.py").write_text(textwrap.dedent(ANALYSIS))
    (tmp_path / "cmds" / "quantile.py").write_text(textwrap.dedent(COMMAND))
    monkeypatch.syspath_prepend(str(tmp_path / "lib"))
    monkeypatch.setattr(commands, "__path__", [*commands.__path__, str(tmp_path / "cmds")])
    yield tmp_path
    for m in ("quantile_analysis", "ductjax.commands.quantile"):
        sys.modules.pop(m, None)
    views.unregister("quantile")


def test_an_analysis_in_two_files_runs_writes_its_group_and_shows_in_the_report(
    two_files, committed, capsys
):
    out = two_files / "paper_mc.h5"
    shutil.copy(committed(FILE), out)
    with h5py.File(out) as f:
        want = {
            c: float(np.quantile(f[f"metrics/{c}/pos_max"][()], 0.9))
            for c in ("backstepping", "backstepping_ipd")
        }
        before = sorted(f)
    assert commands.main(["quantile", STUDY, "--out", str(out), "-q"]) == 0
    assert "wrote /quantile" in capsys.readouterr().out
    with h5py.File(out) as f:
        assert sorted(f) == sorted([*before, "quantile"])  # every other group kept
        for c, v in want.items():
            assert f[f"quantile/{c}"].attrs["pos_max_p90"] == v
    # its --help is the command line's like a built-in's
    with pytest.raises(SystemExit):
        commands.main(["quantile", "--help"])
    assert "90% quantile" in capsys.readouterr().out
    # the report finds the command's view itself, as a fresh process does
    views.unregister("quantile")
    sys.modules.pop("ductjax.commands.quantile")
    report_dir = two_files / "report"
    assert commands.main(["report", str(out), "--report-dir", str(report_dir), "-q"]) == 0
    page = (report_dir / "report.html").read_text()
    assert "<h2>pos_max quantile</h2>" in page
    assert f"{1e3 * want['backstepping']:.1f}" in page
