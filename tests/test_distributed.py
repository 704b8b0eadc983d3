"""Scaling out: several local devices and several processes give the one-device results, bit
for bit. Every run is a subprocess, since the device count and jax.distributed must be set
before JAX starts."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

# 13 samples in chunks of 10: both chunks are uneven over 2 devices (a device call takes a
# multiple of 8 samples, so a chunk of 10 is two calls of 8 with 6 padding rows) and over 2
# processes (shares of 5 + 5, then 2 + 2 with one padding row).
STUDY = """\
[study]
name = "dist"
n_samples = 13
chunk_size = 10
trace_samples = 1
trace_every = 10
[time]
horizon = 1.0
"""
N = 13


def _env(devices: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_NUM_CPU_DEVICES=str(devices))
    env.pop("XLA_FLAGS", None)
    for k in [k for k in env if k.startswith(("SLURM_", "OMPI_"))]:
        del env[k]  # a test run inside a Slurm job must not join it
    return env


def _run_cmd(study: Path, out: Path, *extra: str, prelude: str = "") -> list[str]:
    code = f"{prelude}\nimport sys\nfrom ductjax.commands import main\nsys.exit(main(sys.argv[1:]))"
    return [sys.executable, "-c", code, "run", str(study), "--out", str(out), "--no-report", *extra]


def _single(study: Path, out: Path, devices: int) -> subprocess.CompletedProcess:
    return subprocess.run(
        _run_cmd(study, out), env=_env(devices), capture_output=True, text=True, timeout=600
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes(study: Path, out: Path, *extra: str, n: int = 2, preludes=None):
    """Run n processes of one study on 127.0.0.1; their (returncode, stdout, stderr),
    process 0 first. Output goes to files, so that no process blocks on a full pipe."""
    port = _free_port()
    logs = [(out.with_suffix(f".{i}.out"), out.with_suffix(f".{i}.err")) for i in range(n)]
    procs = []
    try:
        for i, (o, e) in enumerate(logs):
            with open(o, "w") as fo, open(e, "w") as fe:
                procs.append(
                    subprocess.Popen(
                        _run_cmd(
                            study,
                            out,
                            "--coordinator",
                            f"127.0.0.1:{port}",
                            "--num-processes",
                            str(n),
                            "--process-id",
                            str(i),
                            *extra,
                            prelude=(preludes or {}).get(i, ""),
                        ),
                        env=_env(1),
                        stdout=fo,
                        stderr=fe,
                        text=True,
                    )
                )
        for p in procs:
            p.wait(timeout=600)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return [(p.returncode, o.read_text(), e.read_text()) for p, (o, e) in zip(procs, logs)]


def _datasets(path: Path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.split("/")[0] in (
                "metrics",
                "samples",
                "errors",
                "traces",
                "nominal",
            ):
                out[name] = obj[()]

        f.visititems(visit)
    return out


def _assert_bitwise(a: Path, b: Path) -> None:
    da, db = _datasets(a), _datasets(b)
    assert sorted(da) == sorted(db)
    for k in da:
        assert da[k].dtype == db[k].dtype and da[k].tobytes() == db[k].tobytes(), k


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    d = tmp_path_factory.mktemp("dist")
    (d / "dist.toml").write_text(STUDY)
    return d / "dist.toml"


@pytest.fixture(scope="module")
def one_device(study):
    out = study.parent / "one.h5"
    r = _single(study, out, 1)
    assert r.returncode == 0, r.stderr
    return out


def test_two_local_devices_bitwise_and_padding_never_stored(study, one_device):
    out = study.parent / "two.h5"
    r = _single(study, out, 2)
    assert r.returncode == 0, r.stderr
    with h5py.File(one_device, "r") as f1, h5py.File(out, "r") as f2:
        assert f1.attrs["devices"] == 1 and f2.attrs["devices"] == 2
        for c in ("backstepping", "backstepping_ipd"):
            assert f2[f"metrics/{c}/pos_rms"].shape == (N,)
            assert f2[f"errors/{c}/e_pos"].shape[0] == N
        assert f2["samples/mu_y"].shape == (N,)
        # The padding repeats the chunk's last sample: had a padding row been stored, two
        # neighbouring samples would be equal.
        assert np.unique(f2["samples/mu_y"][()]).size == N
    _assert_bitwise(one_device, out)


def test_two_processes_equal_one_process(study, one_device):
    out = study.parent / "procs.h5"
    (rc0, out0, err0), (rc1, out1, err1) = _processes(study, out)
    assert rc0 == 0, err0
    assert rc1 == 0, err1
    assert "paired:" in out0 and f"wrote {out}" in out0
    assert "paired:" not in out1 and "wrote" not in out1  # no second summary
    assert "process 1 of 2" in err1
    with h5py.File(out, "r") as f:
        assert f.attrs["devices"] == 2 and f["metrics/backstepping/pos_rms"].shape == (N,)
    _assert_bitwise(one_device, out)
    assert not Path(str(out) + ".partial").exists()


@pytest.mark.slow
def test_a_dead_process_stops_the_study_and_a_rerun_resumes(study, one_device):
    out = study.parent / "dead.h5"
    # Process 1 dies as it hands over its share of the second chunk.
    die = (
        "import os, ductjax.engine.distributed as d\n"
        "_g, _n = d.gather_to_0, [0]\n"
        "def _die(*a):\n"
        "    _n[0] += 1\n"
        "    if _n[0] == 2:\n"
        "        os._exit(9)\n"
        "    return _g(*a)\n"
        "d.gather_to_0 = _die"
    )
    (rc0, _, err0), (rc1, _, _) = _processes(
        study, out, "--heartbeat-timeout", "3", preludes={1: die}
    )
    assert rc1 == 9 and rc0 != 0
    assert "another task died" in err0 or "heartbeat" in err0, err0[-2000:]
    partial = Path(str(out) + ".partial")
    assert (partial / "chunk_0000000000_0000000010.h5").exists() and not out.exists()

    (rc0, _, err0), (rc1, _, err1) = _processes(study, out)
    assert rc0 == 0 and rc1 == 0, err0 + err1
    _assert_bitwise(one_device, out)


def test_partial_flags_and_cluster_detection(monkeypatch):
    from ductjax.engine import distributed
    from ductjax.model.config import StudyError

    with pytest.raises(StudyError, match="go together"):
        distributed.initialize(None, 2, None)
    with pytest.raises(StudyError, match="process-id 2"):
        distributed.initialize("127.0.0.1:1", 2, 2)
    for k in [k for k in os.environ if k.startswith(("SLURM_", "OMPI_"))]:
        monkeypatch.delenv(k)
    assert not distributed.cluster_detected()
    assert distributed.initialize() is False  # no flags, no cluster: one process
    monkeypatch.setenv("SLURM_NTASKS", "4")  # a batch script outside srun: one process
    assert not distributed.cluster_detected()
    monkeypatch.setenv("SLURM_STEP_NODELIST", "node[01-04]")
    assert distributed.cluster_detected()
