import os
import subprocess
from pathlib import Path

import pytest

import ductjax

# Importing ductjax configures nothing; the tests run as the command line does: float64 and
# one CPU device per core (several tests need 2 devices), set before any JAX operation.
ductjax.configure()
# ...and keep their compiled programs where the command line does, so that a warm machine loads
# them (tests that need another folder, or none, set DUCTJAX_CACHE_DIR themselves).
from ductjax.base import cache  # noqa: E402

_SESSION_CACHE = cache.enable()


@pytest.fixture(autouse=True)
def _the_sessions_cache():
    """After each test, the session's cache folder again. A test of the cache itself, or a
    command run here with another DUCTJAX_CACHE_DIR, repoints (or turns off) JAX's cache for
    the whole process, and monkeypatch restores only the variable: without this, every later
    test of that worker compiled its programs afresh."""
    yield
    if cache._folder() != _SESSION_CACHE:
        cache.enable()  # monkeypatch has put the variable back by now: the session's folder


ROOT = Path(__file__).resolve().parents[1]


def _committed_bytes(rel: str) -> bytes:
    """The committed version of ``rel`` (a path relative to the repository root): ``git show
    HEAD:rel`` in a git checkout, else the working-tree file (an unpacked source tree has
    nothing but its committed files)."""
    try:
        r = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"HEAD:{rel}"], capture_output=True, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired):
        r = None
    if r is not None and r.returncode == 0:
        return r.stdout
    return (ROOT / rel).read_bytes()


@pytest.fixture(scope="session")
def committed(tmp_path_factory):
    """``committed("results/paper_mc/paper_mc.h5")``: a path to a copy of that file as it was
    committed, under one session-wide folder that mirrors the repository's layout.

    The README's main job (``ductjax run studies/paper_mc.toml --overwrite``) rewrites
    results/paper_mc/ in the working tree, and the analysis commands add or replace its
    groups, so a test that read the working-tree file would test whatever the last command
    left there. Every test that reads a committed results file reads it through this."""
    root = tmp_path_factory.mktemp("committed")

    def get(rel: str | os.PathLike) -> Path:
        rel = Path(rel).as_posix()
        out = root / rel
        if not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(_committed_bytes(rel))
        return out

    get.root = root
    return get


@pytest.fixture(
    params=["middle", pytest.param("first-middle-last", marks=pytest.mark.slow)],
    ids=["middle", "first-middle-last"],
)
def kill_points(request):
    """Where a kill-and-resume test kills its command: ``kill_points(n, middle)`` is the
    journal commits to die after, of n. The default run kills once, after the middle one;
    ``-m slow`` adds the edges, the first (one unit kept) and the last (every unit kept, the
    group not yet written), two more child processes per command."""

    def points(n: int, middle: int) -> tuple[int, ...]:
        return (middle,) if request.param == "middle" else (1, middle, n)

    return points


@pytest.fixture
def short_study():
    """A 5-second study dict: small enough to compile and run in seconds."""

    def make(**study):
        return {
            "study": {
                "name": "short",
                "n_samples": 12,
                "chunk_size": 5,
                "trace_samples": 2,
                "trace_every": 10,
            }
            | study,
            "time": {"horizon": 5.0},
        }

    return make


@pytest.fixture
def assert_bitwise_equal():
    """Asserts that two results files hold the same datasets with the same bits."""
    import h5py
    import numpy as np

    def datasets(path):
        out = {}
        with h5py.File(path) as f:
            f.visititems(
                lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None
            )
        return out

    def check(a, b):
        da, db = datasets(a), datasets(b)
        assert sorted(da) == sorted(db)
        for k in da:
            if da[k].dtype.kind in "fiub":
                assert np.array_equal(da[k], db[k], equal_nan=da[k].dtype.kind == "f"), k

    return check
