"""``ductjax bench``: every peer runs the engine's closed loop, and the report has its fields."""

import json

import numpy as np
import pytest

from ductjax import commands
from ductjax.analysis import bench
from ductjax.engine._peers import PEERS, _model, engine, numpy_port
from ductjax.model.metrics import names as metric_names

HEADLINE = ("pos_rms", "pos_max", "effort", "tau_peak")


@pytest.fixture(scope="module")
def spec():
    return bench.bench_spec(batch=4, horizon=0.5)


@pytest.fixture(scope="module")
def reference(spec):
    return engine.run(spec)


def test_peer_model_reports_the_engine_metrics():
    # the peers reproduce declared metrics, in the registry's order, status among them; a
    # metric declared later is compared where both sides have it (bench.compare)
    declared = metric_names()
    assert "status" in _model.METRIC_NAMES
    assert _model.METRIC_NAMES == tuple(m for m in declared if m in _model.METRIC_NAMES)


def _peer_run(peer, spec):
    if peer == "numba":
        pytest.importorskip("numba")
        from ductjax.engine._peers import numba_port

        return numba_port.run(spec)
    if peer == "scipy":
        pytest.importorskip("scipy")
        from ductjax.engine._peers import scipy_port

        return scipy_port.run(spec, trajectories=2)
    if peer == "numpy":
        return numpy_port.run(spec)
    return engine.run(spec, dtype=PEERS[peer][1])


@pytest.mark.parametrize("peer", [p for p in PEERS if p != "ductjax-f64"])
def test_peer_agrees_with_the_engine(peer, spec, reference):
    result = _peer_run(peer, spec)
    verdict = bench.compare(peer, result, reference)
    assert verdict["agrees"], verdict
    assert verdict["max_rel_diff_checked"] <= bench.TOLERANCES.get(peer, bench.DEFAULT_TOLERANCE)
    # the check has teeth: the trajectories (arm phases) differ by far more than 1e-6
    pos_rms = np.asarray(reference["metrics"]["pos_rms"])
    assert pos_rms.min() > 0
    assert np.ptp(pos_rms) / pos_rms.mean() > 1e-4


def test_a_changed_model_is_caught(spec, reference):
    """Agreement fails for a plant 1% heavier, and for a perturbed metric."""
    heavier = dict(spec, plant=dict(spec["plant"], mass=spec["plant"]["mass"] * 1.01))
    pk = _model.pack(heavier)
    m = numpy_port.simulate(pk._replace(model=_model.pack(spec).model), _model.phases(4))
    assert not bench.compare("numpy", {"indices": [0, 1, 2, 3], "metrics": m}, reference)["agrees"]
    bad = {k: np.array(v, copy=True) for k, v in reference["metrics"].items()}
    bad["tau_peak"][2] *= 1 + 1e-5
    verdict = bench.compare("numba", {"indices": reference["indices"], "metrics": bad}, reference)
    assert not verdict["agrees"] and verdict["worst_metric"] == "tau_peak"


def test_report_has_its_fields(tmp_path, capsys):
    out = tmp_path / "bench.json"
    status = commands.main(
        ["bench", "--batch", "4", "--horizon", "0.2", "--peers", "numpy", "--json", str(out)]
    )
    cap = capsys.readouterr()
    printed = cap.out
    assert status == 0, printed
    assert "RK4 steps/s" in printed and "numpy" in printed
    # one progress line per peer (the engine first), then the phase's closing line
    lines = cap.err.splitlines()
    assert lines[0].startswith("[bench] peers 1/2 peers (50.0%)") and "ETA" in lines[0]
    assert "peer ductjax-f64, status ok" in lines[0]
    assert lines[1].startswith("[bench] peers 2/2 peers (100.0%)") and "peer numpy" in lines[1]
    assert lines[2].startswith("[bench] peers done: 2 peers in")
    report = json.loads(out.read_text())
    assert report["schema"] == bench.SCHEMA and report["ok"] is True
    m = report["machine"]
    for key in ("cpu_model", "cores", "python", "versions", "loadavg_before"):
        assert key in m
    for pkg in ("jax", "numpy", "numba"):
        assert pkg in m["versions"]
    assert report["setup"]["rk4_steps"] == 4 * 20 * 10
    assert report["setup"]["disturbance_fraction"] == 0.0
    assert set(report["peers"]) == {"ductjax-f64", "numpy"}
    for name, e in report["peers"].items():
        assert e["status"] == "ok"
        for key in (
            "steps_per_s",
            "ratio",
            "compile_s",
            "wall_s",
            "peak_rss_mb",
            "metrics",
            "agreement",
        ):
            assert key in e, (name, key)
        assert e["steps_per_s"] > 0 and e["peak_rss_mb"] > 0
        assert set(HEADLINE) <= set(e["metrics"])
        assert e["agreement"]["agrees"]
    assert report["peers"]["ductjax-f64"]["ratio"] == 1.0
    assert report["peers"]["ductjax-f64"]["compile_s"] > 0
    assert report["peers"]["numpy"]["compile_s"] is None
    # the NumPy child never imported JAX, so its peak RSS is well below the engine's
    assert report["peers"]["numpy"]["peak_rss_mb"] < report["peers"]["ductjax-f64"]["peak_rss_mb"]
