"""``ductjax report``: files, images, the HTML page, optional groups and bad input."""

import base64
import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import h5py
import matplotlib.image as mpimg
import numpy as np
import pytest

import ductjax
from ductjax.report import draw_in_processes, headline, write_report
from ductjax.store import write_group

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = [
    "fig6a_trajectory",
    "fig6b_velocity_error",
    "fig6c_posture_angle",
    "fig6d_motor_torque",
    "fig7_position_error",
]
MC = ["mc_distributions", "mc_paired_difference", "mc_error_band", "mc_pos_rms_vs_parameters"]
OPTIONAL = [
    "sensitivity_elasticity_backstepping",
    "sensitivity_elasticity_backstepping_ipd",
    "sensitivity_param_grad",
    "tuning_history",
    "gsa_sobol",
]
TINY = {
    "study": {"name": "tiny", "n_samples": 8, "chunk_size": 8, "trace_samples": 2},
    "time": {"horizon": 3.0},
}


@pytest.fixture(scope="module")
def study_file(tmp_path_factory):
    return ductjax.run_study(TINY, out=tmp_path_factory.mktemp("study") / "tiny.h5", progress=False)


@pytest.fixture(scope="module")
def report_dir(study_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    write_report(ductjax.open_results(study_file), out)
    return out


@pytest.fixture(scope="module")
def extended_report(study_file, tmp_path_factory):
    """The tiny study with synthetic /sensitivity, /tuning and /gsa groups, and its report."""
    d = tmp_path_factory.mktemp("extended")
    path = d / "ext.h5"
    shutil.copyfile(study_file, path)
    res = ductjax.open_results(path)
    n = int(res.attrs["n_samples"])
    params = sorted(res.samples)
    sens = {}
    for c, gains in (
        ("backstepping", ["k1", "k2", "k3", "k4"]),
        ("backstepping_ipd", ["k1", "k2", "k3", "k4", "kp", "Ti", "Td", "eta"]),
    ):
        g = np.linspace(-0.3, 0.5, len(gains))
        sens[c] = {
            "attrs": {"metric": "pos_rms", "J": 0.01},
            "gain_names": np.array(gains),
            "grad": g,
            "elasticity": g,
            "fd_grad": g,
            "fd_rel_err": np.full(len(gains), 1e-6),
            "param_grad": {p: np.linspace(0.1, 1.0 + i, n) for i, p in enumerate(params)},
        }
    write_group(path, "sensitivity", sens)
    tune_gains = ["k1", "k2", "k3", "k4", "kp", "Ti", "Td", "eta"]
    write_group(
        path,
        "tuning",
        {
            "backstepping_ipd": {
                "attrs": {"heldout_J_initial": 0.03, "heldout_J_tuned": 0.02},
                "gain_names": np.array(tune_gains),
                "initial": np.ones(8),
                "tuned": np.full(8, 1.5),
                "history": np.exp(-np.arange(10) / 4.0),
            }
        },
    )
    k = len(params)
    write_group(
        path,
        "gsa",
        {
            c: {
                "names": np.array(params),
                "S1": np.linspace(0.05, 0.4, k),
                "S1_conf": np.full(k, 0.02),
                "ST": np.linspace(0.1, 0.5, k),
                "ST_conf": np.full(k, 0.03),
            }
            for c in ("backstepping", "backstepping_ipd")
        },
    )
    write_report(path, d / "out")
    return d / "out"


def _resolved_config(results) -> str:
    """The text of the page's "Resolved configuration" block (no figures drawn)."""
    import html

    from ductjax.report import render_html

    page = render_html(results, [], "png")
    body = page.split("<h2>Resolved configuration</h2>\n<pre>", 1)[1].split("</pre>", 1)[0]
    return html.unescape(body)


def test_resolved_configuration_shows_the_limits_the_verdicts_were_computed_with(
    study_file, tmp_path
):
    """After `verify` with other limits, the page's config shows /requirements' limits (what
    its verdicts judged), not the run's, and the rest of the run's config unchanged."""
    from ductjax.commands.verify import verify
    from ductjax.config import load_study, study_from_toml_text

    run = ductjax.open_results(study_file).config
    a = {"pos_max": 0.0123, "confidence": 0.9}
    b = {"pos_max": 0.0456, "pos_ss": 0.0078, "target_p_fail": 0.05}
    path = tmp_path / "v.h5"
    for ran_with, verified_with in ((None, a), (a, b), (b, b)):
        shutil.copyfile(study_file, path)
        if ran_with is not None:  # as `run` of the study with these limits writes it
            with h5py.File(path, "a") as f:
                f.attrs["config"] = load_study(TINY | {"requirements": ran_with}).to_toml()
        want = load_study(TINY | {"requirements": verified_with})
        verify(want, path, "v.toml")
        res = ductjax.open_results(path)
        text = _resolved_config(res)
        shown = study_from_toml_text(text)
        assert shown.requirements == want.requirements, text
        assert shown == dataclasses.replace(run, requirements=want.requirements)
        if ran_with == verified_with:  # nothing to replace: the stored text as it is
            assert text == res.attrs["config"]
        else:
            assert "# the limits of /requirements" in text
            assert res.config.requirements != want.requirements  # the run's, in the file


class _Page(HTMLParser):
    """Records the open-tag stack (to check balance), every <img> src and every figure id."""

    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.imgs, self.links, self.ids = [], [], [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag == "a":
            self.links.append(a.get("href", ""))
        if tag == "figure":
            self.ids.append(a.get("id"))
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    assert p.errors == [] and p.stack == [], (p.errors, p.stack)
    return p


def _figures(d: Path, ext="png") -> set[str]:
    return {f.stem for f in d.glob(f"*.{ext}")}


def test_report_writes_every_expected_file(report_dir):
    assert _figures(report_dir) == set(NOMINAL + MC)
    assert (report_dir / "report.html").stat().st_size > 10_000


def test_figures_drawn_over_processes_are_the_bytes_one_process_draws(study_file, tmp_path):
    # The report's figures are shared among forked processes; the files, figures and page
    # alike, must be exactly those one process writes in order.
    res = ductjax.open_results(study_file)
    write_report(res, tmp_path / "one", processes=1)
    write_report(res, tmp_path / "three", processes=3)
    names = sorted(f.name for f in (tmp_path / "one").iterdir())
    assert names == sorted(f.name for f in (tmp_path / "three").iterdir())
    assert len(names) == len(NOMINAL + MC) + 1
    for name in names:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "three" / name).read_bytes()


def _pid_drawer(folder: Path, fail_in_child=lambda i: False):
    parent = os.getpid()

    def draw(i: int) -> None:
        if os.getpid() != parent and fail_in_child(i):
            raise RuntimeError(f"child failed on figure {i}")
        time.sleep(0.05)  # long enough for the children to start and take their share
        with open(folder / str(i), "a") as fh:
            fh.write(f"{os.getpid()}\n")

    return draw, parent


def test_each_figure_is_drawn_once_over_the_processes(tmp_path):
    draw, parent = _pid_drawer(tmp_path)
    draw_in_processes(draw, 12, processes=2)
    lines = {int(f.name): f.read_text().split() for f in tmp_path.iterdir()}
    assert sorted(lines) == list(range(12))
    assert all(len(v) == 1 for v in lines.values()), lines  # none drawn twice
    assert {int(v[0]) for v in lines.values()} - {parent}, "no figure was drawn in a child"


@pytest.mark.parametrize("how", ["raises", "dies"])
def test_figures_a_child_did_not_finish_are_drawn_here(tmp_path, how):
    def fail(i):
        if how == "dies":
            os._exit(9)  # killed mid-figure: nothing reported, nothing cleaned up
        return True

    draw, parent = _pid_drawer(tmp_path, fail)
    draw_in_processes(draw, 8, processes=3)
    lines = {int(f.name): f.read_text().split() for f in tmp_path.iterdir()}
    assert sorted(lines) == list(range(8))
    assert all(v == [str(parent)] for v in lines.values()), lines


def test_a_child_that_dies_holding_the_next_figure_leaves_it_to_this_process(tmp_path):
    # A child killed right after taking its figure (with no lock to leave held) must not
    # hang the others: the figure is drawn here.
    draw, parent = _pid_drawer(tmp_path, lambda i: os.kill(os.getpid(), signal.SIGKILL))
    draw_in_processes(draw, 6, processes=2)
    assert sorted(int(f.name) for f in tmp_path.iterdir()) == list(range(6))


_CTRL_C = """
import os, signal, sys, threading, time
import jax
from ductjax.report import draw_in_processes

jax.numpy.ones(3).block_until_ready()  # as in ductjax run: JAX's threads are up

def resend(unraisable, hook=sys.unraisablehook):
    # A SIGINT handled while Python code runs in a garbage-collector callback (JAX has one)
    # raises KeyboardInterrupt there, and the collector swallows it: Ctrl-C again, until one
    # is seen outside such a callback. From another thread, a moment later: one sent from
    # here would be handled here, and swallowed too.
    if issubclass(unraisable.exc_type, KeyboardInterrupt):
        threading.Timer(0.05, os.killpg, (os.getpgrp(), signal.SIGINT)).start()
    else:
        hook(unraisable)

sys.unraisablehook = resend

def draw(i):
    if i == 2:
        os.killpg(os.getpgrp(), signal.SIGINT)  # a Ctrl-C: the whole process group
    time.sleep(0.2)

try:
    draw_in_processes(draw, 20, processes=3)
except KeyboardInterrupt:
    try:
        os.waitpid(-1, os.WNOHANG)
    except ChildProcessError:
        sys.exit(0)  # interrupted, and every child was waited for
    sys.exit("a child was left behind")
sys.exit("no KeyboardInterrupt")
"""


def test_an_interrupt_reaches_this_process_and_ends_the_children():
    # SIGINT to the whole process group (in a session of its own, so that the signal stays
    # there): the children ignore it, the parent raises KeyboardInterrupt and waits for
    # every child first. An interrupt that the garbage collector swallowed is sent again.
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [sys.executable, "-c", _CTRL_C],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        start_new_session=True,
    )
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "2"])
def test_processes_must_be_a_positive_int(bad):
    with pytest.raises(ValueError, match="processes"):
        draw_in_processes(lambda i: None, 3, processes=bad)


def test_a_figure_that_cannot_be_drawn_raises_here(tmp_path):
    def draw(i):
        if i == 3:
            raise ValueError("figure 3 cannot be drawn")
        (tmp_path / str(i)).write_text("ok")

    with pytest.raises(ValueError, match="figure 3"):
        draw_in_processes(draw, 6, processes=2)
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)  # every child was waited for


def test_images_are_readable_and_not_blank(report_dir, extended_report):
    for d in (report_dir, extended_report):
        for f in d.glob("*.png"):
            img = mpimg.imread(f)
            assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, f
            assert float(img[..., :3].var()) > 1e-4, f"{f.name} is blank"
            # more than axes and text: at least a few distinct colours (the controllers')
            assert len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 20, f.name


def test_html_parses_and_embeds_every_figure(report_dir, study_file):
    page = _parse(report_dir / "report.html")
    assert page.ids == MC + NOMINAL
    assert len(page.imgs) == len(MC + NOMINAL)
    for src in page.imgs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    text = (report_dir / "report.html").read_text(encoding="utf-8")
    res = ductjax.open_results(study_file)
    # the headline is computed from /summary/paired pos_rms
    assert headline(res.summary, res.paired).replace("'", "&#x27;") in text
    # the resolved configuration, escaped, and the provenance
    assert "name = &quot;tiny&quot;" in text and "[uncertainty" in text
    for key in (
        "ductjax_version",
        "jax_version",
        "seed",
        "created",
        "backend",
        "devices",
        "wall_time_s",
    ):
        assert f">{key}<" in text
    # the summary table: mean with 95% CI, p50, p95, n_ok, for both controllers
    s = res.summary["backstepping_ipd"]["pos_rms"]
    assert f"{s['mean']:.4g} [{s['ci95_lo']:.4g}, {s['ci95_hi']:.4g}]" in text
    assert f"{s['p95']:.4g}" in text and "n_ok = 8 of 8" in text
    assert "Robustness study: tiny" in text


def test_report_without_sensitivity_has_no_optional_figures(report_dir):
    assert not _figures(report_dir) & set(OPTIONAL)
    assert "Robust gain tuning" not in (report_dir / "report.html").read_text()


def test_report_with_sensitivity_tuning_and_gsa_groups(extended_report):
    assert _figures(extended_report) == set(NOMINAL + MC + OPTIONAL)
    page = _parse(extended_report / "report.html")
    assert set(page.ids) == set(NOMINAL + MC + OPTIONAL)
    text = (extended_report / "report.html").read_text()
    assert "Robust gain tuning" in text and "heldout_J_tuned" in text


def test_simulate_file_reports_nominal_figures_only(tmp_path):
    path, _ = ductjax.simulate(
        {"study": {"name": "nom"}, "time": {"horizon": 3.0}}, tmp_path / "nom.h5"
    )
    page = write_report(path, tmp_path / "out", fmt="svg")
    assert _figures(tmp_path / "out", "svg") == set(NOMINAL)
    p = _parse(page)
    assert p.ids == NOMINAL
    assert all(src.startswith("data:image/svg+xml;base64,") for src in p.imgs)
    assert "Nominal run only" in page.read_text()


def test_pdf_figures_are_linked(study_file, tmp_path):
    res = ductjax.open_results(study_file)
    res.metrics, res.summary, res.paired, res.errors, res.samples = {}, {}, {}, {}, {}
    page = write_report(res, tmp_path, fmt="pdf")
    p = _parse(page)
    assert p.imgs == [] and sorted(p.links) == sorted(f"{n}.pdf" for n in NOMINAL)
    assert all((tmp_path / link).read_bytes()[:4] == b"%PDF" for link in p.links)


def test_samples_that_all_failed_draw_no_empty_figures(study_file, tmp_path):
    res = ductjax.open_results(study_file)
    for c in res.metrics:
        res.metrics[c]["status"][:] = 2  # diverged
    for m in res.paired["backstepping_ipd"]:
        res.paired["backstepping_ipd"][m] = dict(
            mean=np.nan, ci95_lo=np.nan, ci95_hi=np.nan, win_rate=np.nan, n_ok=0
        )
    page = write_report(res, tmp_path)
    assert _figures(tmp_path) == set(NOMINAL)
    assert "No paired backstepping / backstepping_ipd samples finished ok" in page.read_text()


@pytest.mark.parametrize(
    "pos_rms_diff, winner",
    [
        ((0.012, 0.009, 0.015, 1.0), "backstepping + I-PD is more robust"),
        ((-0.004, -0.006, -0.002, 0.1), "backstepping is more robust"),
        ((0.001, -0.002, 0.004, 0.6), "No clear difference"),
    ],
)
def test_headline_names_the_winner_and_the_margin(pos_rms_diff, winner):
    d, lo, hi, win = pos_rms_diff
    summary = {
        c: {"pos_rms": {"mean": m, "p95": 2 * m}}
        for c, m in (("backstepping", 0.04), ("backstepping_ipd", 0.04 - d))
    }
    paired = {
        "backstepping_ipd": {
            "pos_rms": {"mean": d, "ci95_lo": lo, "ci95_hi": hi, "win_rate": win, "n_ok": 40}
        }
    }
    text = headline(summary, paired)
    assert text.startswith(winner)
    assert f"{1000 * abs(d):.3g} mm" in text and f"{100 * win:.0f}%" in text
    if winner != "No clear difference":
        worse_mean = 0.04 if d > 0 else 0.04 - d
        assert f"{100 * abs(d) / worse_mean:.0f}% less" in text


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "ductjax", "report", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def test_bad_files_exit_2_with_one_line(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5\n")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["schema"] = "someone-else/3"
        f.create_dataset("x", data=np.arange(3))
    for path, words in (
        (text, "not an HDF5 file"),
        (other, "schema is 'someone-else/3'"),
        (tmp_path / "missing.h5", "no such results file"),
    ):
        r = _cli(path, "--out", tmp_path / "out")
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("ductjax: error:") and words in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def paper(committed):
    """The committed results/paper_mc/paper_mc.h5 (not the working tree's: the README's main
    job rewrites that one)."""
    return committed("results/paper_mc/paper_mc.h5")


@pytest.fixture(scope="module")
def paper_report(tmp_path_factory, paper):
    """The committed paper study's page with the figures of its tuning, sensitivity and gsa
    sections, which the tests below read; the grid's figures, most of the drawing time for
    1000 samples, are left out (the tiny studies above draw every one)."""
    from ductjax import report
    from ductjax.plots import use_controllers

    res = ductjax.open_results(paper)
    use_controllers(res.controllers, res.labels)  # as write_report does
    specs = [s for s in report.report_figures(res) if s.name.startswith(report._SECTION_FIGURES)]
    out = tmp_path_factory.mktemp("paper")
    written = list(zip(specs, report._save_figures(specs, out, "png")))
    return report.render_html(res, written, "png"), out


@pytest.fixture(scope="module")
def paper_report_full(tmp_path_factory, paper):
    """The committed paper study's whole report, as `ductjax report` writes it."""
    if shutil.which("chromium") is None and shutil.which("chromium-browser") is None:
        pytest.skip("no chromium (Debian: apt-get install chromium)")
    out = tmp_path_factory.mktemp("paper_full")
    return write_report(paper, out).read_text(), out


def _rows(text: str, start: str, end: str = "</table>") -> list[list[str]]:
    """The cells (tags stripped) of the first table after ``start``."""
    import re

    body = text[text.index(start) :]
    body = body[body.index("<table>") : body.index(end)]
    return [
        [re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>", r)]
        for r in re.findall(r"<tr[^>]*>(.*?)</tr>", body, re.S)
    ]


def test_paper_report_tuning_table_compares_paper_and_tuned_gains(paper_report, paper):
    text, _ = paper_report
    with h5py.File(paper, "r") as f:
        g = f["tuning"]["backstepping_ipd"]
        a = dict(g.attrs)
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in g["gain_names"][...]]
        initial, tuned = g["initial"][...], g["tuned"][...]

    def ci(k):
        return f"{a[k]:.4g} [{a[k + '_ci95_lo']:.4g}, {a[k + '_ci95_hi']:.4g}]"

    rows = _rows(text, "Robust gain tuning")
    assert rows[0][1:-1] == names and "held-out mean pos_rms [m] [95% CI]" == rows[0][-1]
    assert rows[1] == [
        "paper gains (the study's)",
        *(f"{v:.4g}" for v in initial),
        ci("heldout_J_initial"),
    ]
    assert rows[2] == ["tuned gains", *(f"{v:.4g}" for v in tuned), ci("heldout_J_tuned")]
    n_held = int(a["heldout_stop"] - a["heldout_start"])
    assert rows[3][0].startswith("improvement (paired")
    assert rows[3][1] == (
        f"tuned better on {100 * a['heldout_win_rate']:.0f} % of the "
        f"{n_held} held-out samples (win rate {a['heldout_win_rate']:.4g})"
    )
    assert rows[3][2] == ci("heldout_improvement")
    # the raw attributes are still there, folded away
    tuning = text[text.index("Robust gain tuning") : text.index("Gain sensitivity")]
    assert "<details><summary>All tuning attributes</summary>" in tuning
    assert tuning.index("heldout_J_initial_ci95_hi") > tuning.index("<details>")


def test_paper_report_sensitivity_and_gsa_lead_with_the_most_influential(paper_report, paper):
    text, _ = paper_report
    with h5py.File(paper, "r") as f:
        s = f["sensitivity"]["backstepping"]
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in s["gain_names"][...]]
        e = s["elasticity"][...]
        top_gain = names[int(np.argmax(np.abs(e)))]
        q = f["gsa"]["backstepping_ipd"]
        params = [n.decode() if isinstance(n, bytes) else str(n) for n in q["names"][...]]
        top_param = params[int(np.argmax(q["ST"][...]))]
    sens = text[text.index("<h2>Gain sensitivity</h2>") : text.index("<h2>Global sensitivity</h2>")]
    lead = sens[sens.index('<p class="lead">') : sens.index("</p>")]
    from ductjax.plots import label_of

    assert (
        f"{top_gain} for {label_of('backstepping')} (elasticity {e[np.argmax(np.abs(e))]:+.3g}"
    ) in lead
    # headline, then the figures, then the details
    assert (
        sens.index("lead")
        < sens.index('id="sensitivity_elasticity_backstepping"')
        < sens.index("<details>")
    )
    gsa = text[text.index("<h2>Global sensitivity</h2>") :]
    lead = gsa[gsa.index('<p class="lead">') : gsa.index("</p>")]
    assert f"{top_param} for {label_of('backstepping_ipd')} (ST" in lead
    assert gsa.index("lead") < gsa.index('id="gsa_sobol"') < gsa.index("<details>")
    # the section figures are not repeated in the grid
    assert text.count('id="gsa_sobol"') == 1


def test_error_band_legend_sits_outside_the_data():
    import matplotlib

    matplotlib.use("Agg")
    from ductjax import plots

    t = np.linspace(0.0, 10.0, 50)
    band = (np.zeros_like(t), 0.5 + 0 * t, 1.0 + 0 * t)
    fig = plots.plot_error_band(t, {"backstepping": band, "backstepping_ipd": band})
    fig.canvas.draw()
    ax = fig.axes[0]
    legend = ax.get_legend().get_window_extent()
    data = ax.get_window_extent()
    assert legend.x0 >= data.x1  # right of the axes: it covers no band
    assert legend.x1 <= fig.bbox.x1 + 1  # and still inside the figure


_BROWSER_CHECK = """<script>
window.addEventListener('load', () => {
  const W = document.documentElement.clientWidth;
  const imgs = [...document.images];
  const out = {width: W, height: document.documentElement.scrollHeight, images: imgs.length,
    unloaded: imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length,
    overflowing: [...document.querySelectorAll('table')]
      .filter(t => t.getBoundingClientRect().right > W + 0.5).length,
    scroll_width: document.documentElement.scrollWidth};
  const p = document.createElement('pre'); p.id = 'browser-check';
  p.textContent = JSON.stringify(out); document.body.appendChild(p);
});
</script>"""


@pytest.mark.slow
def test_paper_report_renders_in_headless_chromium(paper_report_full):
    """The page as a browser lays it out at 1,300 px: every image decoded, no table wider
    than the page; a full-page screenshot is left next to it for a look by eye."""
    import json
    import re

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium (Debian: apt-get install chromium)")
    text, out = paper_report_full
    page = out / "check.html"  # a copy with the check script: report.html stays as written
    page.write_text(text.replace("</body>", _BROWSER_CHECK + "</body>"))
    flags = [
        chromium,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--virtual-time-budget=10000",
    ]
    dom = subprocess.run(
        [*flags, "--window-size=1300,2000", "--dump-dom", page.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    check = json.loads(re.search(r'<pre id="browser-check">([^<]*)</pre>', dom).group(1))
    assert check["width"] == 1300
    assert check["images"] == text.count("<img ") > 0 and check["unloaded"] == 0
    assert check["overflowing"] == 0 and check["scroll_width"] <= 1300
    shot = out / "report_1300.png"
    subprocess.run(
        [*flags, f"--window-size=1300,{check['height']}", f"--screenshot={shot}", page.as_uri()],
        capture_output=True,
        timeout=120,
        check=True,
    )
    assert mpimg.imread(shot).shape[1] == 1300
