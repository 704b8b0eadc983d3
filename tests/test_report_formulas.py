"""The report's worst-case and margin sections for formula requirements: the searches of
``/worst_case/<c>/requirements/<name>`` and the margins against ρ ≥ 0 of
``/margin/<c>/<name>`` (docs/results-format.md), read from the committed duct study; and the
metric searches of paper_mc rendered as before."""

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
from test_report_robust import assert_figure, tables_of

import ductjax
from ductjax.figures import views
from ductjax.figures.plots import label_of
from ductjax.figures.views._format import display_unit

ROOT = Path(__file__).resolve().parents[1]
DUCT = ROOT / "results" / "duct_requirements" / "duct_requirements.h5"
PAPER = ROOT / "results" / "paper_mc"


def _shown(v: float, unit: str) -> str:
    """ρ as the report prints it: −∞ for a diverged run, else 3 significant digits in the
    display unit."""
    if math.isinf(v):
        return "−∞" if v < 0 else "∞"
    return f"{v * display_unit(unit)[1]:.3g}".replace("-", "−")


@pytest.fixture(scope="module")
def duct_report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("duct")
    shutil.copy(DUCT, tmp / "d.h5")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run(
        [sys.executable, "-m", "ductjax", "report", str(tmp / "d.h5"), "--report-dir", str(tmp)],
        check=True,
        env=env,
        capture_output=True,
    )
    return tmp


def test_formula_worst_cases_and_margins_in_the_report(duct_report):
    page = (duct_report / "report.html").read_text("utf-8")
    tables = tables_of(duct_report / "report.html")
    with h5py.File(DUCT, "r") as f:
        wc, mg = f["worst_case"], f["margin"]
        ctrls = list(wc)
        names = list(wc[ctrls[0]]["requirements"])
        assert names
        for r in names:
            rows = {row[0]: row[1:] for row in tables[f"worst_case_{r}"]}
            heads = tables[f"worst_case_{r}"][0][1:]
            assert heads == [label_of(c) for c in ctrls]
            worst = next(v for k, v in rows.items() if k.startswith("worst ρ"))
            mc = next(v for k, v in rows.items() if k.startswith("lowest Monte Carlo ρ"))
            head = next(k for k in rows if k.startswith("worst ρ"))
            unit = {"[mm]": "m", "[deg]": "rad"}.get(head.split()[-1], "")
            for j, c in enumerate(ctrls):
                a = wc[c]["requirements"][r].attrs
                assert worst[j] == _shown(float(a["value"]), unit)
                assert mc[j] == _shown(float(a["mc_min"]), unit)
                assert rows["formula"][j] == a["formula"]
            assert_figure(duct_report / f"worst_case_trajectories_{r}.png")
            assert f"{r} ρ = " in page.split("</div>")[0]
        labels = [row[1] for row in tables["margin"][1:]]
        for c in mg:
            for r in mg[c]:
                a = mg[c][r].attrs
                assert f"{r}: {a['formula']}, ρ ≥ 0" in labels
    assert "≤ 0<" not in page  # no formula labelled as a limit at 0


def test_metric_searches_render_as_committed():
    """paper_mc's worst-case and margin tables, and their findings, as its committed report
    has them (drawn before formula searches were shown)."""
    results = ductjax.open_results(PAPER / "paper_mc.h5")
    committed = tables_of(PAPER / "report.html")
    html, said = "", []
    for v in views.registered():
        if v.name in ("worst_case", "margin"):
            tree = v.tree(results)
            html += v.section(tree, results, [])
            said += [f.html for f in v.findings(tree, results)]
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"paper_sections_{os.getpid()}.html"
    tmp.write_text(html, "utf-8")
    now = tables_of(tmp)
    tmp.unlink()
    ids = ["worst_case", "worst_case_cross", "margin", "margin_per_parameter"]
    assert {k: now.get(k) for k in ids} == {k: committed.get(k) for k in ids}
    assert said and "ρ" not in html + "".join(said)
    page = (PAPER / "report.html").read_text("utf-8")
    for line in said:
        assert f"<p>{line}</p>" in page
