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
from ductjax.figures.plots import label_of
from ductjax.figures.report import (
    draw_in_processes,
    headline,
    render_html,
    report_figures,
    write_report,
)
from ductjax.store import write_group

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = [
    "fig6a_trajectory",
    "fig6b_velocity_error",
    "fig6c_posture_angle",
    "fig6d_motor_torque",
    "fig7_position_error",
]
# in page order: the summary's figures, then the paired comparison's
MC = ["mc_distributions", "mc_error_band", "mc_pos_rms_vs_parameters", "mc_paired_difference"]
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

    from ductjax.figures.report import render_html

    page = render_html(results, [], "png")
    body = page.split("<h2>Resolved configuration</h2>\n<pre>", 1)[1].split("</pre>", 1)[0]
    return html.unescape(body)


def test_resolved_configuration_shows_the_limits_the_verdicts_were_computed_with(
    study_file, tmp_path
):
    """After `verify` with other limits, the page's config shows /requirements' limits (what
    its verdicts judged), not the run's, and the rest of the run's config unchanged."""
    from ductjax.commands.verify import verify
    from ductjax.model.config import load_study, study_from_toml_text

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
from ductjax.figures.report import draw_in_processes

jax.numpy.ones(3).block_until_ready()  # as in ductjax run: JAX's threads are up

# Ctrl-C handled as in a terminal: a command a shell without job control starts in the
# background (`cmd &` in a script) inherits SIGINT ignored, and Python then leaves it so.
signal.signal(signal.SIGINT, signal.default_int_handler)

# For the message if no KeyboardInterrupt comes: a byte per SIGINT that reached this process
# at the C level (the Python handler is left as it is), and who sent the first.
seen, wake = os.pipe()
os.set_blocking(seen, False)
os.set_blocking(wake, False)
signal.set_wakeup_fd(wake)
parent = os.getpid()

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
        who = "this process" if os.getpid() == parent else "a child"
        os.write(2, f"figure 2, and the SIGINT, from {who} at {time.monotonic():.2f}\\n".encode())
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
try:
    n = len(os.read(seen, 1024))
except BlockingIOError:
    n = 0
sys.exit(f"no KeyboardInterrupt at {time.monotonic():.2f}; SIGINT reached this process {n} times")
"""


def test_an_interrupt_reaches_this_process_and_ends_the_children():
    # SIGINT to the whole process group (in a session of its own, so that the signal stays
    # there): the children ignore it, the parent raises KeyboardInterrupt and waits for
    # every child first. An interrupt that the garbage collector swallowed is sent again.
    # The script installs Python's own SIGINT handler, so the test also runs where pytest
    # itself was started in the background (with SIGINT ignored, which a child inherits).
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
            # (each pixel's 8-bit RGB packed into one integer: np.unique over rows of a
            # megapixel image takes seconds per figure, over integers milliseconds)
            rgb = np.rint(img[..., :3] * 255).astype(np.uint32)
            colours = np.unique((rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2])
            assert len(colours) > 20, f.name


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
    # the summary table: mean with 95% CI, p50, p95 in mm, n_ok, for both controllers
    s = res.summary["backstepping_ipd"]["pos_rms"]
    mm = {k: f"{1000 * s[k]:.3g}" for k in ("mean", "ci95_lo", "ci95_hi", "p95")}
    assert f"{mm['mean']} [{mm['ci95_lo']}, {mm['ci95_hi']}]" in text
    assert f"<td>{mm['p95']}</td>" in text and "n_ok = 8 of 8" in text
    assert "pos_rms [mm]" in text
    assert "Robustness study: tiny" in text


def test_report_without_sensitivity_has_no_optional_figures(report_dir):
    assert not _figures(report_dir) & set(OPTIONAL)
    assert "Robust gain tuning" not in (report_dir / "report.html").read_text()


def test_report_with_sensitivity_tuning_and_gsa_groups(extended_report):
    assert _figures(extended_report) == set(NOMINAL + MC + OPTIONAL)
    page = _parse(extended_report / "report.html")
    assert set(page.ids) == set(NOMINAL + MC + OPTIONAL)
    text = (extended_report / "report.html").read_text()
    assert "Robust gain tuning" in text and ">tuned gains<" in text


def test_a_command_draws_its_group_figures_from_the_tree_alone(extended_report, tmp_path):
    """What `ductjax sensitivity` draws after writing its group: the view's figures from the
    tree and the study config only (the spread of each parameter from the study's draws),
    the same index as from the results file's /samples."""
    from ductjax.figures import views

    res = ductjax.open_results(extended_report.parent / "ext.h5")
    tree = res.extra["sensitivity"]
    paths = views.group_figures("sensitivity", tree, tmp_path, config=res.config)
    assert {p.stem for p in paths} == {n for n in OPTIONAL if n.startswith("sensitivity_")}
    from ductjax.figures.views.gains import spread_scaled_index

    alone = spread_scaled_index(tree["backstepping"], views.study_only(res.config))
    stored = spread_scaled_index(tree["backstepping"], res)
    assert set(alone) == set(stored) == set(res.samples)
    for p in alone:
        assert alone[p]["index"] == pytest.approx(stored[p]["index"], rel=1e-12)
    g = tree["backstepping"]
    for p, v in alone.items():  # mean |dm/dp| x sd(p) / J, by hand
        x = res.samples[p]
        want = np.mean(np.abs(g["param_grad"][p])) * np.std(x) / g["attrs"]["J"]
        assert v["index"] == pytest.approx(want, rel=1e-12)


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
        r = _cli(path, "--report-dir", tmp_path / "out")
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
    from ductjax.figures import report
    from ductjax.figures.plots import use_controllers

    res = ductjax.open_results(paper)
    use_controllers(res.controllers, res.labels)  # as write_report does
    sections = ("tuning_", "sensitivity_", "gsa_")
    specs = [s for s in report.report_figures(res) if s.name.startswith(sections)]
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
    body = body[body.index("<table") :]
    body = body[: body.index(end)]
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

    def ci(k):  # in mm
        v = [1000 * a[k + x] for x in ("", "_ci95_lo", "_ci95_hi")]
        return f"{v[0]:.3g} [{v[1]:.3g}, {v[2]:.3g}]"

    rows = _rows(text, "Robust gain tuning")
    assert rows[0][1:-1] == names and "held-out mean pos_rms [mm] [95% CI]" == rows[0][-1]
    assert rows[1] == [
        "paper gains (the study's)",
        *(f"{v:.4g}" for v in initial),
        ci("heldout_J_initial"),
    ]
    assert rows[2] == ["tuned gains", *(f"{v:.4g}" for v in tuned), ci("heldout_J_tuned")]
    n_held = int(a["heldout_stop"] - a["heldout_start"])
    assert rows[3][0].startswith("improvement (paired")
    assert rows[3][1] == (
        f"tuned better on {100 * a['heldout_win_rate']:.0f} % of the {n_held} held-out samples"
    )
    assert rows[3][2] == ci("heldout_improvement")
    # the settings, folded away, in words: no raw attribute names
    tuning = text[text.index("Robust gain tuning") : text.index("Gain sensitivity")]
    assert "<details><summary>Tuning settings</summary>" in tuning
    settings = _rows(tuning, "Tuning settings")
    assert ["CVaR weight λ", f"{a['cvar_weight']:g}"] in settings
    assert ["steps", str(int(a["steps"]))] in settings
    assert "heldout_J_initial" not in tuning and "cvar_weight" not in tuning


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
    from ductjax.figures.plots import label_of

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


def _legends_clear_of_the_data(fig) -> None:
    """Every legend of ``fig`` overlaps no axes and stays inside the figure."""
    fig.canvas.draw()
    legends = list(fig.legends) + [a.get_legend() for a in fig.axes if a.get_legend()]
    assert legends
    for leg in legends:
        box = leg.get_window_extent()
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent()), (leg, ax.get_title())
        assert box.x1 <= fig.bbox.x1 + 1 and box.x0 >= -1


def _figure_data(k: int = 50):
    t = np.linspace(0.0, 10.0, k)
    sig = {
        "t": t,
        "X": t,
        "Y": np.sin(t),
        "Xr": t,
        "Yr": np.sin(t),
        "ex": 0.01 * np.cos(t),
        "ey": 0.01 * np.sin(t),
        "tau_R": np.cos(t),
        "tau_L": np.sin(t),
    }
    return t, {"backstepping": sig, "backstepping_ipd": dict(sig, Y=np.cos(t))}


def _requirement_figures(t):
    """The ρ distributions and the worst samples' figure, on made-up data."""
    from ductjax.figures import plots

    rho = {"f": {"backstepping": np.r_[-np.inf, -0.1, 0.2], "backstepping_ipd": np.r_[0.1, 0.3, 2]}}
    counts = {"f": {"backstepping": (2, 1, 3), "backstepping_ipd": (0, 0, 3)}}
    panel = {
        "title": "f",
        "t": t,
        "real": {"e_pos": np.abs(np.sin(t))},
        "bool": {"in_corner": t > 5},
        "units": {"e_pos": "m"},
        "thresholds": [("e_pos", 0.5, False)],
        "intervals": np.array([[1.0, 2.0], [6.0, 6.01]]),
    }
    rows = [[dict(panel, controller=c) for c in ("backstepping", "backstepping_ipd")]] * 2
    return (
        plots.plot_rho_distributions(
            rho | {"g": rho["f"]}, {}, {"f": "m"}, counts=counts | {"g": counts["f"]}
        ),
        plots.plot_worst_violations(rows),
    )


def test_legends_sit_outside_the_data():
    """The error band, the motor torques (Fig. 6d), p_fail against the limit, the
    worst-case runs, the requirements' ρ and worst samples: each legend is beside the axes,
    on no data."""
    from ductjax.figures import plots

    t, runs = _figure_data()
    band = (np.zeros_like(t), 0.5 + 0 * t, 1.0 + 0 * t)
    x = np.linspace(0, 0.1, 20)
    curve = {"x": x, "p": 1 - x * 9, "lo": 0.5 - x * 4, "hi": 1 + 0 * x}
    pfail = {m: {"limit": 0.05, **dict.fromkeys(runs, curve)} for m in ("pos_max", "pos_ss")}
    for fig in (
        plots.plot_error_band(t, {"backstepping": band, "backstepping_ipd": band}),
        plots.plot_motor_torque(runs),
        plots.plot_p_fail_vs_limit(
            pfail, {"pos_max": "m", "pos_ss": "m"}, 0.95, target_p_fail=0.01
        ),
        plots.plot_worst_case_runs(runs, runs),
        plots.plot_trajectory(runs),
        *_requirement_figures(t),
    ):
        _legends_clear_of_the_data(fig)
        plots.plt.close(fig)


def test_error_bands_are_told_apart_where_they_overlap():
    """Each controller's p5–p95 band is edged by two lines in its colour and hatched with a
    hatch of its own, so two overlapping bands do not blend into one colour."""
    from matplotlib.colors import to_hex

    from ductjax.figures import plots

    t = np.linspace(0.0, 10.0, 50)
    band = (np.zeros_like(t), 0.5 + 0 * t, 1.0 + 0 * t)
    fig = plots.plot_error_band(t, {"backstepping": band, "backstepping_ipd": band})
    ax = fig.axes[0]
    hatches = set()
    for c in ("backstepping", "backstepping_ipd"):
        col = plots.color_of(c)
        lines = [ln for ln in ax.get_lines() if to_hex(ln.get_color()) == col.lower()]
        assert len(lines) == 3  # median and both edges
        hatched = [
            p
            for p in ax.collections
            if p.get_hatch() and to_hex(p.get_edgecolor()[0]) == col.lower()
        ]
        assert len(hatched) == 1
        hatches.add(hatched[0].get_hatch())
    assert len(hatches) == 2
    plots.plt.close(fig)


def test_colours_follow_the_controller_name_in_every_study():
    from ductjax.figures import plots

    try:
        plots.use_controllers(["backstepping_ipd"])
        alone = plots.color_of("backstepping_ipd")
        plots.use_controllers(["backstepping", "backstepping_ipd"])
        assert (
            plots.color_of("backstepping_ipd")
            == alone
            == plots.CONTROLLER_COLORS["backstepping_ipd"]
        )
        assert plots.color_of("backstepping") == plots.CONTROLLER_COLORS["backstepping"]
        # a user controller keeps its colour from one study to the next
        plots.use_controllers(["my_controller"])
        mine = plots.color_of("my_controller")
        plots.use_controllers(["backstepping_ipd", "backstepping", "my_controller"])
        assert plots.color_of("my_controller") == mine
        assert mine not in plots.CONTROLLER_COLORS.values()
        # and five of them in one study are five colours
        plots.use_controllers([f"c{i}" for i in range(5)])
        assert len({plots.color_of(f"c{i}") for i in range(5)}) == 5
    finally:
        plots.use_controllers(("backstepping", "backstepping_ipd"))


def test_a_registered_view_reaches_the_page_with_no_other_edit(study_file, tmp_path):
    """A new group, its view registered from outside the report: its section, figure,
    verdict line and words in the first line appear, at the view's place on the page."""
    from ductjax.figures import plots, views

    path = tmp_path / "fake.h5"
    shutil.copyfile(study_file, path)
    write_group(
        path,
        "fake_analysis",
        {"backstepping": {"attrs": {"score": 0.25}, "curve": np.linspace(0.0, 1.0, 7)}},
    )

    def figures(tree, results):
        y = np.asarray(tree["backstepping"]["curve"])

        def draw():
            fig, ax = plots.plt.subplots()
            ax.plot(y, color=plots.color_of("backstepping"))
            return fig

        return [views.FigureSpec("fake_curve", "The fake curve.", draw)]

    def section(tree, results, figs):
        score = tree["backstepping"]["attrs"]["score"]
        return f"<h2>Fake analysis</h2>\n<p>score {score:g}</p>\n" + "\n".join(figs)

    views.register(
        views.View(
            "fake_analysis",
            "Fake analysis",
            figures=figures,
            section=section,
            findings=lambda tree, results: [views.Finding("fake", "The fake line.")],
            holds="the fake analysis (/fake_analysis)",
        )
    )
    try:
        page = write_report(path, tmp_path / "out")
    finally:
        views.unregister("fake_analysis")
    text = page.read_text("utf-8")
    assert "<h2>Fake analysis</h2>\n<p>score 0.25</p>" in text
    fig = text[text.index("<h2>Fake analysis</h2>") : text.index("<h2>Nominal run</h2>")]
    assert 'id="fake_curve"' in fig and "data:image/png;base64," in fig
    assert (tmp_path / "out" / "fake_curve.png").stat().st_size > 1000
    head = text[text.index('<div class="headline">') : text.index("<h2>")]
    assert "The fake line." in head
    assert "the fake analysis (/fake_analysis)" in text
    # unregistered, the group is in the file but not on the page (its page and figure
    # list, without drawing the figures again)
    res = ductjax.open_results(path)
    again = render_html(res, [], "png")
    assert "Fake analysis" not in again and "fake_curve" not in {
        s.name for s in report_figures(res)
    }
    assert "<code>/fake_analysis</code>, which no registered view shows." in again


def test_the_report_module_names_no_results_group():
    """report.py loops over the registered views: no group's name is written in it."""
    import re

    from ductjax.figures import views

    src = (ROOT / "ductjax" / "figures" / "report.py").read_text("utf-8")
    names = {v.name for v in views.registered()} | {
        "metrics",
        "samples",
        "errors",
        "traces",
        "paired",
        "mc",
    }
    assert len(names) >= 14
    assert [n for n in sorted(names) if re.search(rf"\b{n}\b", src)] == []


def test_paper_report_opens_with_the_verdict(paper_report, paper):
    """The five first lines, checked against the file's arrays: the best controller and by
    how much, the requirements' verdict, the worst case, the margin, the driving parameter."""
    import re

    text, _ = paper_report
    head = text[text.index('<div class="headline">') : text.index("</div>")]
    assert text.index('<div class="headline">') < text.index("<h2>")  # before any section
    lines = [re.sub(r"<[^>]+>", "", x) for x in re.findall(r"<p>(.*?)</p>", head, re.S)]
    assert len(lines) == 5, lines
    with h5py.File(paper, "r") as f:
        m = {c: {k: f["metrics"][c][k][()] for k in f["metrics"][c]} for c in f["metrics"]}
        wc = {c: dict(f["worst_case"][c].attrs) for c in f["worst_case"]}
        mg = {c: {k: dict(g[k].attrs) for k in g} for c, g in f["margin"].items()}
        grad = {p: f["sensitivity/backstepping/param_grad"][p][()] for p in f["samples"]}
        J = f["sensitivity/backstepping"].attrs["J"]
        samples = {p: f["samples"][p][()] for p in f["samples"]}
    bs, ipd = m["backstepping"], m["backstepping_ipd"]
    d = np.mean(bs["pos_rms"] - ipd["pos_rms"])
    assert lines[0].startswith("Best: backstepping + I-PD, mean pos_rms ")
    assert f"{1000 * ipd['pos_rms'].mean():.3g} mm: {1000 * d:.3g} mm" in lines[0]
    assert f"({100 * d / bs['pos_rms'].mean():.0f} %) lower than backstepping" in lines[0]
    # any limit broken (or not ok): the study's pos_max <= 0.05 m, pos_ss <= 0.02 m
    for c, ms in m.items():
        broke = (ms["pos_max"] > 0.05) | (ms["pos_ss"] > 0.02) | (ms["status"] != 0)
        assert f"{label_of(c)} {100 * broke.mean():.0f} %" in lines[1]
    assert "failed: no controller meets them" in lines[1]
    assert lines[1].startswith("Requirements (pos_max ≤ 50 mm, pos_ss ≤ 20 mm;")
    for c, a in wc.items():
        assert f"{label_of(c)} pos_max {1000 * a['value']:.3g} mm (at {a['faces']}" in lines[2]
    for c, g in mg.items():
        k = min(g, key=lambda k: g[k]["alpha_lo"])
        assert f"{label_of(c)} α = {g[k]['alpha_lo']:.2g} (binding: {k}" in lines[3]
    index = {p: np.mean(np.abs(grad[p])) * np.std(samples[p][: len(grad[p])]) / J for p in grad}
    top = max(index, key=index.get)
    assert top == "mu_y"
    assert lines[4].startswith("The parameter that drives it: mu_y (spread-scaled index")
    assert f"{index[top]:.3g} (backstepping)" in lines[4]


def test_paper_report_tables_in_display_units(paper_report, paper):
    """The summary in mm and degrees with the unit in each row's name; no sat_fraction row
    without a torque limit; counts as integers; the worst-case table one column per
    controller."""
    text, _ = paper_report
    with h5py.File(paper, "r") as f:
        s = dict(f["summary/backstepping/pos_rms"].attrs)
        h = dict(f["summary/backstepping/heading_rms"].attrs)
    rows = {r[0]: r[1:] for r in _rows(text, "<h2>Monte Carlo summary</h2>")[2:]}
    assert rows["pos_rms [mm]"][:3] == [
        f"{1000 * s['mean']:.3g} [{1000 * s['ci95_lo']:.3g}, {1000 * s['ci95_hi']:.3g}]",
        f"{1000 * s['p50']:.3g}",
        f"{1000 * s['p95']:.3g}",
    ]
    assert rows["heading_rms [deg]"][1] == f"{np.degrees(h['p50']):.3g}"
    assert "sat_fraction" not in text and "n_ok = 1000 of 1000" in text
    wc = _rows(text, "<h2>Worst case</h2>")
    assert len(wc[0]) == 3 and ["cost [forward runs]", "858", "858"] in wc


_BROWSER_CHECK = """<script>
window.addEventListener('load', () => {
  const W = document.documentElement.clientWidth;
  const imgs = [...document.images];
  const rows = t => [...t.rows].map(r => r.getBoundingClientRect());
  const out = {width: W, height: document.documentElement.scrollHeight, images: imgs.length,
    unloaded: imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length,
    // a table's own width: that of its widest row (the table element scrolls inside itself)
    widest_table: Math.max(...[...document.querySelectorAll('table')]
      .map(t => Math.max(0, ...rows(t).map(r => r.width)))),
    overflowing: [...document.querySelectorAll('table')]
      .filter(t => t.getBoundingClientRect().right > W + 0.5).length,
    headline_bottom: document.querySelector('.headline').getBoundingClientRect().bottom,
    scroll_width: document.documentElement.scrollWidth};
  const p = document.createElement('pre'); p.id = 'browser-check';
  p.textContent = JSON.stringify(out); document.body.appendChild(p);
});
</script>"""


@pytest.mark.slow
@pytest.mark.parametrize("width", [1400, 800])
def test_paper_report_renders_in_headless_chromium(paper_report_full, width):
    """The page as a browser lays it out at 1,400 and 800 px: every image decoded, no table
    wider than 1,200 px nor than the page, the verdict on the first screen (900 px high);
    a screenshot of that screen is left next to it for a look by eye."""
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
        f"--window-size={width},900",
    ]
    dom = subprocess.run(
        [*flags, "--dump-dom", page.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    check = json.loads(re.search(r'<pre id="browser-check">([^<]*)</pre>', dom).group(1))
    assert check["width"] == width
    assert check["images"] == text.count("<img ") > 0 and check["unloaded"] == 0
    assert check["overflowing"] == 0 and check["scroll_width"] <= width
    assert check["widest_table"] <= min(1200, width)
    assert check["headline_bottom"] < 900
    shot = out / f"report_{width}.png"
    subprocess.run(
        [*flags, f"--screenshot={shot}", (out / "report.html").as_uri()],
        capture_output=True,
        timeout=120,
        check=True,
    )
    assert mpimg.imread(shot).shape[1] == width
