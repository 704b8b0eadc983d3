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


def test_compiling_is_a_phase_between_the_lines_of_the_one_it_interrupts():
    from ductjax.base.progress import compiling

    out, clock = io.StringIO(), Clock()
    p = Progress("run", stream=out, clock=clock)
    p.compile_ticks_s = (60.0, 60.0)  # no tick line in this test's fraction of a second
    with p, p.showing_compiles():
        p.phase("samples", total=100, unit="sample")
        with compiling(2):
            clock.t += 3.25
        with compiling(0):  # nothing to compile: nothing shown
            clock.t += 1.0
        clock.t += 1.0
        p.update(20)
    assert out.getvalue().splitlines() == [
        "[run] compiling 2 programs, 0 s",
        "[run] compiling done: 2 programs in 3.2 s",
        # 20 samples in the 2 s that were not the compile's: 10 samples/s, 80 left: 8 s
        "[run] samples 20/100 samples (20.0%), 10.00 samples/s, ETA 8 s",
        "[run] samples done: 20 samples in 2 s",
    ]


def test_compiling_shows_its_elapsed_time_while_it_lasts():
    import re
    import time

    from ductjax.base.progress import compiling

    out = io.StringIO()
    p = Progress("run", stream=out)
    p.compile_ticks_s = (0.02, 0.02)
    with p.showing_compiles(), compiling(1):
        time.sleep(0.2)
    lines = out.getvalue().splitlines()
    assert lines[0] == "[run] compiling 1 program, 0 s"
    ticks = [ln for ln in lines[1:-1] if re.fullmatch(r"\[run\] compiling 1 program, \d+ s", ln)]
    assert len(ticks) >= 2 and len(ticks) == len(lines) - 2
    assert re.fullmatch(r"\[run\] compiling done: 1 program in 0\.\d s", lines[-1])


def test_compiling_is_shown_only_by_an_open_display_that_shows_compiles():
    from ductjax.base.progress import compiling

    out, quiet = io.StringIO(), io.StringIO()
    p = Progress("run", stream=out)
    with compiling(1):  # no display shows compiles
        pass
    with p.showing_compiles():
        pass
    with compiling(1):  # closed again
        pass
    with Progress("run", stream=quiet, quiet=True).showing_compiles(), compiling(1):
        pass
    assert out.getvalue() == "" and quiet.getvalue() == ""


def test_compiling_on_a_terminal_is_a_bar_and_the_interrupted_bar_comes_back():
    from ductjax.base.progress import compiling

    out = Tty()
    p = Progress("run", stream=out)
    p.compile_ticks_s = (60.0, 60.0)
    with p, p.showing_compiles():
        p.phase("samples", total=4, unit="sample")
        with compiling(2):
            pass
        p.update(3)
    text = out.getvalue()
    assert "run: compiling" in text and "2/2" in text and "run: samples" in text and "3/4" in text
    assert "[run]" not in text


def test_run_shows_compiling_as_a_phase_from_an_empty_cache_and_quiet_shows_none(tmp_path):
    import os
    import re
    import subprocess
    import sys

    study = tmp_path / "c.toml"
    # one controller: one cold compile shows the phase as well as two
    study.write_text(
        '[study]\nname = "c"\nn_samples = 4\nchunk_size = 2\ncontrollers = ["backstepping"]\n'
        "[time]\nhorizon = 0.2\n"
    )
    env = os.environ | {"DUCTJAX_CACHE_DIR": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "ductjax", "run", str(study), "--no-report"]
    first = subprocess.run(
        cmd + ["--out", str(tmp_path / "a.h5")], env=env, capture_output=True, text=True
    )
    assert first.returncode == 0, first.stderr
    err = first.stderr.splitlines()
    start = err.index("[c] compiling 1 program, 0 s")  # the controller's rollout
    done = [
        i
        for i, ln in enumerate(err)
        if re.fullmatch(r"\[c\] compiling done: 1 program in \d+\.\d s", ln)
    ]
    samples = [i for i, ln in enumerate(err) if ln.startswith("[c] samples ")]
    assert done and start < done[0] < samples[0]
    quiet = subprocess.run(
        cmd + ["--out", str(tmp_path / "b.h5"), "-q"], env=env, capture_output=True, text=True
    )
    assert quiet.returncode == 0 and "compiling" not in quiet.stderr and "[c]" not in quiet.stderr
