"""The report's worst-case and margin sections: the tables carry the numbers of the file's
``/worst_case`` and ``/margin`` attributes, the worst-case figure is drawn from the stored
signals, and neither section appears without its group."""

import os
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import h5py
import matplotlib.image as mpimg
import numpy as np
import pytest

import ductjax
from ductjax.figures.plots import label_of
from ductjax.figures.report import write_report
from ductjax.store import write_group

ROOT = Path(__file__).resolve().parents[1]
CTRLS = ("backstepping", "backstepping_ipd")


class Tables(HTMLParser):
    """The cell texts of every <table id=...> of a page: id -> rows -> cells."""

    def __init__(self):
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self._id = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self._id = dict(attrs).get("id")
            if self._id:
                self.tables[self._id] = []
        elif tag == "tr" and self._id:
            self.tables[self._id].append([])
        elif tag in ("td", "th") and self._id:
            self._cell = []

    def handle_endtag(self, tag):
        if tag == "table":
            self._id = None
        elif tag in ("td", "th") and self._id and self._cell is not None:
            self.tables[self._id][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def tables_of(page: Path) -> dict[str, list[list[str]]]:
    p = Tables()
    p.feed(page.read_text("utf-8"))
    return p.tables


def g3(v, k: float = 1.0) -> str:
    """How the report prints a number in its display unit (3 significant digits; k: the
    factor from the stored unit, 1000 for m -> mm)."""
    x = k * float(v)
    return (f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}").replace("-", "−")


#: stored unit -> factor to the report's display unit (mm, degrees)
TO_SHOWN = {"m": 1e3, "rad": 180 / np.pi}


def assert_figure(path: Path) -> None:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert np.std(img[..., :3]) > 0.01  # not blank: lines drawn on the white canvas


def check_worst_case_table(page: Path, wc: dict) -> None:
    """Every cell of the worst-case and cross tables against the file's attributes ``wc``
    (controller -> {"attrs", "params", "cross"}): one column per controller, lengths in mm,
    angles in degrees, the cost an integer."""
    from ductjax.model.params import units

    t = tables_of(page)
    labels = {c: label_of(c) for c in wc}
    table = t["worst_case"]
    assert table[0][1:] == [labels[c] for c in wc]
    rows = {r[0]: r[1:] for r in table[1:]}
    m = next(iter(wc.values()))["attrs"]["metric"]
    ctrls = list(wc)
    assert rows["metric"] == [wc[c]["attrs"]["metric"] for c in ctrls]
    assert rows[f"worst {m} [mm]"] == [g3(wc[c]["attrs"]["value"], 1e3) for c in ctrls]
    assert rows[f"largest Monte Carlo {m} [mm]"] == [
        g3(wc[c]["attrs"]["mc_max"], 1e3) for c in ctrls
    ]
    assert rows["cost [forward runs]"] == [
        str(round(wc[c]["attrs"]["n_simulations"])) for c in ctrls
    ]
    assert rows["on the box faces"] == [wc[c]["attrs"]["faces"] for c in ctrls]
    u = units()
    params = sorted(next(iter(wc.values()))["params"])
    shown = {"m": "mm", "rad": "deg", "1": ""}
    for p in params:
        unit = shown.get(u[p], u[p])
        head = f"{p} [{unit}]" if unit else p
        k = TO_SHOWN.get(u[p], 1.0)
        assert rows[head] == [g3(wc[c]["params"][p], k) for c in ctrls], p
    assert len(rows) == 5 + len(params)
    cross = t["worst_case_cross"]
    whose = cross[0][1:]
    for r in cross[1:]:
        c = next(k for k, v in labels.items() if v == r[0])
        w = [next(k for k, v in labels.items() if v == h) for h in whose]
        assert r[1:] == [g3(wc[c]["cross"][x], 1e3) for x in w]


def read_groups(path: Path) -> tuple[dict, dict]:
    """(/worst_case, /margin) attributes of a results file, read with h5py directly."""
    with h5py.File(path, "r") as f:
        wc = {
            c: {
                "attrs": dict(g.attrs),
                "params": dict(g["params"].attrs),
                "cross": dict(g["cross"].attrs),
            }
            for c, g in f["worst_case"].items()
        }
        mg = (
            {
                c: {
                    k: {
                        "attrs": dict(m.attrs),
                        "per": {p: dict(q.attrs) for p, q in m.get("per_parameter", {}).items()},
                    }
                    for k, m in g.items()
                }
                for c, g in f["margin"].items()
            }
            if "margin" in f
            else {}
        )
    return wc, mg


def alpha_cells(a: dict) -> list[str]:
    """[meets at α, breaks at α, the worst value there in mm]."""
    if a["meets_at_study_box"]:
        return ["≥ 1 (meets at the study box)", "–", "–"]
    return [g3(a["alpha_lo"]), g3(a["alpha_hi"]), g3(a["value_hi"], 1e3)]


def check_margin_table(page: Path, mg: dict) -> None:
    """One row per controller and requirement: the limit in mm, the α bracket and the worst
    value in mm at the breaking α (the unit in the header)."""
    t = tables_of(page)
    labels = {c: label_of(c) for c in mg}
    assert t["margin"][0] == [
        "controller",
        "requirement",
        "meets at α",
        "breaks at α",
        "worst value at the breaking α [mm]",
    ]
    want = [
        [labels[c], f"{k} ≤ {g3(m['attrs']['limit'], 1e3)} mm", *alpha_cells(m["attrs"])]
        for c, g in mg.items()
        for k, m in g.items()
    ]
    assert t["margin"][1:] == want
    per = [
        [labels[c], f"{k} ≤ {g3(m['attrs']['limit'], 1e3)} mm", p, *alpha_cells(a)]
        for c, g in mg.items()
        for k, m in g.items()
        for p, a in m["per"].items()
    ]
    if not per:
        assert "margin_per_parameter" not in t
        return
    assert t["margin_per_parameter"][1:] == per


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    d = tmp_path_factory.mktemp("robust")
    path = ductjax.run_study(
        {"study": {"name": "tiny", "n_samples": 8}, "time": {"horizon": 2.0}},
        out=d / "tiny.h5",
        progress=False,
    )
    return d, path


def test_no_groups_no_sections(plain):
    d, path = plain
    page = write_report(ductjax.open_results(path), d / "plain")
    text = page.read_text("utf-8")
    assert "Worst case</h2>" not in text and "Robustness margins" not in text
    assert not (d / "plain" / "worst_case_trajectories.png").exists()


# a /margin requirement met at the study's box
MEETS = {"attrs": {"metric": "pos_max", "limit": 0.02, "alpha_lo": 1.0, "meets_at_study_box": True}}


def synthetic_worst_case(nominal: dict) -> dict:
    """A /worst_case tree with distinct numbers in every cell, its signals those of the
    ``nominal`` runs (Results.nominal) shifted visibly."""
    wc = {}
    for i, c in enumerate(CTRLS):
        sig = dict(nominal[c]["signals"])
        sig["ex"] = sig["ex"] + 0.01 * (i + 1)  # a visibly different worst-case run
        wc[c] = {
            "attrs": {
                "metric": "pos_max",
                "value": 0.0123 + i,
                "mc_max": 0.0111 + i,
                "n_simulations": 1234.0 + i,
                "faces": "mu_y hi" if i else "interior",
            },
            "params": {"attrs": {"mu_y": 0.61 + i, "mu_x": 0.071 + i}},
            "cross": {"attrs": {w: 0.5 + i + 0.01 * j for j, w in enumerate(CTRLS)}},
            "history": np.ones((2, 2)),
            "signals": sig,
        }
    return wc


def test_synthetic_groups_tables_and_figure(plain, tmp_path):
    """Hand-made groups with distinct numbers: each lands in its own cell."""
    _, src = plain
    path = tmp_path / "syn.h5"
    path.write_bytes(src.read_bytes())
    write_group(path, "worst_case", synthetic_worst_case(ductjax.open_results(path).nominal))
    mg = {
        CTRLS[0]: {
            "pos_max": {
                "attrs": {
                    "metric": "pos_max",
                    "limit": 0.02,
                    "alpha_lo": 0.375,
                    "alpha_hi": 0.3828,
                    "value_hi": 0.0201,
                    "meets_at_study_box": False,
                },
                "per_parameter": {
                    "mu_y": {"attrs": {"limit": 0.02, "alpha_lo": 1.0, "meets_at_study_box": True}}
                },
            }
        },
        CTRLS[1]: {"pos_max": MEETS},
    }
    write_group(path, "margin", mg)
    out = tmp_path / "rep"
    page = write_report(ductjax.open_results(path), out)
    wc_f, mg_f = read_groups(path)
    check_worst_case_table(page, wc_f)
    check_margin_table(page, mg_f)
    assert ["0.375", "0.383", "20.1"] == tables_of(page)["margin"][1][2:]
    assert_figure(out / "worst_case_trajectories.png")


def test_a_file_with_only_a_worst_case_says_it_holds_no_samples(plain, tmp_path, monkeypatch):
    """What `worst-case --out new.h5` makes without `run`: the study's root attributes and
    drawn /samples (n_samples of them, none simulated) and /worst_case. The page must not
    count Monte Carlo samples it does not hold."""
    from ductjax.analysis.study import study_draws
    from ductjax.store import ensure_study_file

    _, src = plain
    done = ductjax.open_results(src)
    monkeypatch.chdir(tmp_path)  # no finished file of the study where it would look
    path = ensure_study_file(done.config, tmp_path / "new.h5", study_draws)
    write_group(path, "worst_case", synthetic_worst_case(done.nominal))
    res = ductjax.open_results(path)
    assert res.attrs["n_samples"] == 8 and len(res.samples["mu_y"]) == 8 and not res.metrics
    page = write_report(res, tmp_path / "rep")
    text = page.read_text("utf-8")
    assert "Monte Carlo samples of the uncertain plant" not in text
    assert "The file holds the worst-case search (/worst_case)." in text
    check_worst_case_table(page, read_groups(path)[0])
    # with a margin as well, both are named
    write_group(path, "margin", {CTRLS[0]: {"pos_max": MEETS}})
    text = write_report(path, tmp_path / "rep2").read_text("utf-8")
    assert (
        "The file holds the worst-case search (/worst_case) and the robustness margins (/margin)."
    ) in text


@pytest.mark.slow
def test_cli_worst_case_margin_report(tmp_path):
    """The commands end to end: worst-case stores the signals, margin its bracket, and the
    report shows both with the file's numbers and draws the worst-case figure."""
    toml = tmp_path / "tiny.toml"
    toml.write_text(
        "\n".join(
            [
                "[study]",
                'name = "tiny"',
                "n_samples = 16",
                f'out = "{tmp_path / "r.h5"}"',
                "trace_every = 1",
                "[time]",
                "horizon = 2.0",
                "[worst_case]",
                "n_starts = 2",
                "steps = 2",
                "n_disturbances = 1",
                "margin_starts = 2",
                "margin_steps = 2",
            ]
        )
        + "\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))

    def cli(*args):
        subprocess.run(
            [sys.executable, "-m", "ductjax", *args],
            cwd=tmp_path,
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )

    cli("run", str(toml))
    path = tmp_path / "r.h5"
    cli("worst-case", str(toml))
    with h5py.File(path, "r") as f:
        g = f["worst_case"][CTRLS[0]]
        k = len(f["nominal"][CTRLS[0]]["t"])
        for c in CTRLS:  # one disturbance draw, every control step kept: the stored run's
            s = f["worst_case"][c]["signals"]  # max e_pos is the forward value itself
            assert s["ex"].shape == (k,)
            assert np.hypot(s["ex"][()], s["ey"][()]).max() == pytest.approx(
                f["worst_case"][c].attrs["value"], rel=1e-9
            )
        limit = 0.5 * float(g.attrs["value"])
    cli("margin", str(toml), "--metric", "pos_max", "--limit", repr(limit), "--parameters", "1")
    cli("report", str(path), "--report-dir", str(tmp_path / "rep"))
    page = tmp_path / "rep" / "report.html"
    wc, mg = read_groups(path)
    check_worst_case_table(page, wc)
    check_margin_table(page, mg)
    assert_figure(tmp_path / "rep" / "worst_case_trajectories.png")
