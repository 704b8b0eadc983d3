"""The progress display: the plain lines (what a log and CI see), the bar, and --quiet."""

import argparse
import io

import pytest

from ductjax.base.progress import Progress, add_quiet_argument


class Clock:
    """A clock that moves only when told to [s]."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_plain_lines_name_the_phase_count_rate_eta_and_info():
    out, clock = io.StringIO(), Clock()
    with Progress("tune", stream=out, clock=clock) as p:
        p.phase("descend", total=10, unit="step")
        clock.t += 4.0
        p.update(2, objective=0.0451234, best=0.04498)
        clock.t += 4.0
        p.update(2, objective=0.05, best=0.04498)
    lines = out.getvalue().splitlines()
    # 2 steps in 4 s: 0.5 steps/s, 8 steps left: ETA 16 s
    assert lines[0] == (
        "[tune] descend 2/10 steps (20.0%), 0.50 steps/s, ETA 16 s, objective 0.04512, best 0.04498"
    )
    assert lines[1] == (
        "[tune] descend 4/10 steps (40.0%), 0.50 steps/s, ETA 12 s, objective 0.05, best 0.04498"
    )
    assert lines[2] == "[tune] descend done: 4 steps in 8 s"
    assert len(lines) == 3


def test_phases_follow_each_other_and_each_has_its_own_rate():
    out, clock = io.StringIO(), Clock()
    with Progress("sensitivity", stream=out, clock=clock) as p:
        p.phase("forward", total=4, unit="chunk")
        clock.t += 2.0
        p.update(4)
        p.phase("gradient", total=4, unit="chunk")
        clock.t += 8.0
        p.update(1)
        p.phase("fd check", total=None, unit="pass")
        clock.t += 1.0
        p.update(1)
    assert out.getvalue().splitlines() == [
        "[sensitivity] forward 4/4 chunks (100.0%), 2.00 chunks/s, ETA 0 s",
        "[sensitivity] forward done: 4 chunks in 2 s",
        "[sensitivity] gradient 1/4 chunks (25.0%), 0.12 chunks/s, ETA 24 s",
        "[sensitivity] gradient done: 1 chunk in 8 s",
        "[sensitivity] fd check 1 pass, 1.00 passes/s",
        "[sensitivity] fd check done: 1 pass in 1 s",
    ]


def test_a_resumed_phase_counts_only_this_sessions_work_as_speed():
    out, clock = io.StringIO(), Clock()
    p = Progress("run", stream=out, clock=clock)
    p.phase("samples", total=1000, unit="sample", done=600)
    clock.t += 10.0
    p.update(100)
    # 100 samples in 10 s (not 700): 10 samples/s, 300 left: 30 s
    assert out.getvalue() == "[run] samples 700/1000 samples (70.0%), 10.00 samples/s, ETA 30 s\n"


def test_every_s_thins_the_lines_but_keeps_the_first_and_the_last():
    out, clock = io.StringIO(), Clock()
    p = Progress("worst-case", stream=out, clock=clock, every_s=5.0)
    p.phase("ascend", total=10)
    for _ in range(10):
        clock.t += 1.0
        p.update()
    counts = [line.split()[2] for line in out.getvalue().splitlines()]
    assert counts == ["1/10", "6/10", "10/10"]


def test_quiet_writes_nothing():
    out = Tty()
    with Progress("tune", stream=out, quiet=True) as p:
        p.phase("descend", total=3)
        p.update(3, best=1.0)
    assert out.getvalue() == ""


def test_a_terminal_gets_a_tqdm_bar_with_the_phase_and_info():
    out = Tty()
    with Progress("tune", stream=out) as p:
        p.phase("descend", total=4, unit="step")
        p.update(3, best=0.25)
    text = out.getvalue()
    assert "tune: descend" in text and "3/4" in text and "best=0.25" in text
    assert "[tune]" not in text  # no plain lines on a terminal


def test_update_before_a_phase_is_a_programming_error():
    with pytest.raises(RuntimeError, match="before Progress.phase"):
        Progress("x", stream=io.StringIO()).update()


def test_quiet_argument():
    parser = argparse.ArgumentParser()
    add_quiet_argument(parser)
    assert parser.parse_args(["--quiet"]).quiet and parser.parse_args(["-q"]).quiet
    assert not parser.parse_args([]).quiet


def test_run_shows_sample_lines_on_stderr_and_quiet_silences_them(tmp_path, capsys):
    from ductjax.commands import main as cli_main

    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "s"\nn_samples = 4\nchunk_size = 2\n[time]\nhorizon = 0.2\n')
    out = tmp_path / "x.h5"
    assert cli_main(["run", str(study), "--out", str(out), "--no-report"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert any(ln.startswith("[s] samples 2/4 samples (50.0%)") and "ETA" in ln for ln in err)
    assert any(ln.startswith("[s] samples 4/4 samples (100.0%)") for ln in err)
    assert any(ln.startswith("[s] samples done: 4 samples in") for ln in err)
    assert cli_main(["run", str(study), "--out", str(out), "--no-report", "--overwrite", "-q"]) == 0
    assert "[s]" not in capsys.readouterr().err
