"""Ctrl-C ends every command with exit status 130 and one line, also in the middle of a cold
XLA compile: it used to segfault there (exit 139, 7 of 8 tries, at 6-9 s into
``ductjax worst-case`` with an empty cache), or be swallowed and run on to exit 0."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

STUDY = """[study]
name = "w"
n_samples = 8
trace_samples = 0
[time]
horizon = 1.0
[requirements]
pos_max = 0.05
[worst_case]
n_starts = 2
steps = 2
n_disturbances = 2
"""


def _guarded(pid: int) -> bool:
    """Whether the child watches for SIGINT yet: its signal pipe (commands/_interrupt.py) is
    the only socket it opens."""
    fds = Path(f"/proc/{pid}/fd")
    try:
        return any(os.readlink(f).startswith("socket:") for f in fds.iterdir())
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/fd").exists(), reason="reads /proc")
@pytest.mark.parametrize(
    "command, resumes",
    [("worst-case", True), ("margin", True), ("run", True), ("sensitivity", False)],
)
def test_ctrl_c_during_a_cold_compile_exits_130_with_one_line(tmp_path, command, resumes):
    (tmp_path / "w.toml").write_text(STUDY)
    (tmp_path / "cache").mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), DUCTJAX_CACHE_DIR=str(tmp_path / "cache"))
    child = subprocess.Popen(
        [sys.executable, "-m", "ductjax", command, "w.toml", "--out", "w.h5"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.monotonic()
    while not _guarded(child.pid) and child.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    time.sleep(1.0)  # into the first compile (an empty cache: it takes minutes)
    sent = 0
    while child.poll() is None and time.monotonic() - t0 < 240:  # until it reacts
        child.send_signal(signal.SIGINT)
        sent += 1
        try:
            child.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
    out, err = child.communicate(timeout=60)
    assert child.returncode == 130, (child.returncode, sent, err[-2000:])
    lines = [x for x in err.splitlines() if x.startswith("ductjax:")]
    assert len(lines) == 1 and lines[0].startswith("ductjax: interrupted;"), err[-2000:]
    assert ("resume" in lines[0]) == resumes, lines
    assert "Traceback" not in err and "Segmentation" not in err, err[-2000:]
    assert not (tmp_path / "w.h5").exists()
