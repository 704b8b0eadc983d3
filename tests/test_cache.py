"""The persistent compilation cache: where it lives, that importing the library leaves JAX
alone, and that it can never change a result (docs/performance.md)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ductjax.base import cache


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DUCTJAX_CACHE_DIR", str(tmp_path / "c"))
    assert cache.cache_dir() == tmp_path / "c"
    monkeypatch.setenv("DUCTJAX_CACHE_DIR", "none")
    assert cache.cache_dir() is None
    monkeypatch.setenv("DUCTJAX_CACHE_DIR", "NONE")
    assert cache.cache_dir() is None
    monkeypatch.delenv("DUCTJAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "ductjax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "ductjax"


def test_importing_the_library_leaves_the_cache_setting_alone(tmp_path):
    env = os.environ | {"DUCTJAX_CACHE_DIR": str(tmp_path / "c")}
    out = subprocess.run(
        [sys.executable, "-c", "import ductjax, jax; print(jax.config.jax_compilation_cache_dir)"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out.strip() == "None"
    assert not (tmp_path / "c").exists()


#: Three programs, each compiled after enable() with DUCTJAX_CACHE_DIR = argv[1], argv[2],
#: argv[3] in turn (JAX opens its cache folder once per process).
_THREE_FOLDERS = """
import os, sys
import jax, jax.numpy as jnp
from ductjax.base import cache
jax.config.update("jax_enable_x64", True)
programs = (lambda x: x * 2.0 + 1.0, lambda x: x * 3.0 - 1.0, lambda x: x * 5.0 + 2.0)
for folder, f in zip(sys.argv[1:], programs):
    os.environ["DUCTJAX_CACHE_DIR"] = folder
    cache.enable()
    jax.jit(f)(jnp.ones(3)).block_until_ready()
"""


def test_a_second_folder_in_one_process_gets_the_programs_compiled_after_it(tmp_path):
    """A command run again in one process (ductjax.commands.main, as the tests do) with
    another DUCTJAX_CACHE_DIR keeps its programs in the folder it names, and with ``none``
    in no folder."""
    a, b = tmp_path / "a", tmp_path / "b"
    subprocess.run([sys.executable, "-c", _THREE_FOLDERS, str(a), str(b), "none"], check=True)
    lambdas = {
        p: sorted(x.name for x in p.iterdir() if x.name.startswith("jit__lambda")) for p in (a, b)
    }
    assert len(lambdas[a]) == 1 and len(lambdas[b]) == 1, lambdas
    assert lambdas[a] != lambdas[b]


def _run(study: Path, out: Path, cache_dir: Path) -> subprocess.CompletedProcess:
    env = os.environ | {"DUCTJAX_CACHE_DIR": str(cache_dir)}
    return subprocess.run(
        [sys.executable, "-m", "ductjax", "run", str(study), "--out", str(out), "--no-report"],
        env=env,
        capture_output=True,
        text=True,
    )


@pytest.mark.slow
def test_warm_and_corrupt_cache_give_the_cold_results_bitwise(tmp_path, assert_bitwise_equal):
    study = tmp_path / "s.toml"
    study.write_text(
        '[study]\nname = "c"\nn_samples = 12\nchunk_size = 8\n'
        "trace_samples = 2\n[time]\nhorizon = 2.0\n"
    )
    cdir = tmp_path / "cache"
    cold = _run(study, tmp_path / "cold.h5", cdir)
    assert cold.returncode == 0, cold.stderr
    entries = sorted(p for p in cdir.rglob("*") if p.is_file())
    assert entries, "the cold run wrote no cache entry"
    stamp = {p: p.stat().st_mtime_ns for p in entries}

    warm = _run(study, tmp_path / "warm.h5", cdir)
    assert warm.returncode == 0, warm.stderr
    assert_bitwise_equal(tmp_path / "cold.h5", tmp_path / "warm.h5")
    # A second run compiles nothing: it writes no new entry.
    assert sorted(p for p in cdir.rglob("*") if p.is_file()) == entries
    assert {p: p.stat().st_mtime_ns for p in entries} == stamp

    rng = np.random.default_rng(0)
    for p in entries:  # overwrite bytes of every entry, keeping its size
        data = bytearray(p.read_bytes())
        at = rng.integers(0, len(data), size=max(1, len(data) // 16))
        for i in at:
            data[i] ^= 0xFF
        p.write_bytes(bytes(data))
    bad = _run(study, tmp_path / "bad.h5", cdir)
    assert bad.returncode == 0, bad.stderr
    assert_bitwise_equal(tmp_path / "cold.h5", tmp_path / "bad.h5")
    (tmp_path / "bad.h5").unlink()
    for p in entries:  # and truncated entries
        p.write_bytes(p.read_bytes()[:7])
    short = _run(study, tmp_path / "bad.h5", cdir)
    assert short.returncode == 0, short.stderr
    assert_bitwise_equal(tmp_path / "cold.h5", tmp_path / "bad.h5")


def test_cache_off(tmp_path, monkeypatch):
    monkeypatch.setenv("DUCTJAX_CACHE_DIR", "none")
    assert cache.enable() is None


def test_a_cache_folder_that_cannot_be_made_is_said_once(tmp_path, monkeypatch):
    """DUCTJAX_CACHE_DIR naming a file: the cache is off, and a warning names the path."""
    (tmp_path / "a_file").write_text("")
    monkeypatch.setenv("DUCTJAX_CACHE_DIR", str(tmp_path / "a_file"))
    with pytest.warns(RuntimeWarning, match=r"compilation cache off: cannot use .*a_file"):
        assert cache.enable() is None
    env = os.environ | {"DUCTJAX_CACHE_DIR": str(tmp_path / "a_file")}
    missing = str(tmp_path / "missing.toml")
    run = subprocess.run(
        [sys.executable, "-m", "ductjax", "run", missing], env=env, capture_output=True, text=True
    )
    warning, error = run.stderr.splitlines()  # one line each
    assert warning.startswith("ductjax: warning: compilation cache off: cannot use "), warning
    assert run.returncode == 2 and error.startswith("ductjax: error: "), error
