"""A metric is one declaration in ductjax.model.metrics (docs/architecture.md, "Where a new piece goes").

The proof: a metric declared in a fixture, and nowhere else, reaches ``/metrics``, ``/summary``
(and ``/summary/paired``), ``/nominal``, the report page, ``to_pandas`` and the study file's
metric keys; the existing metrics keep their bits, their bootstrap streams included. A file
written before a metric existed reads with that metric absent.
"""

import contextlib
import shutil

import h5py
import jax
import numpy as np
import pytest

from ductjax.analysis.study import run_study
from ductjax.base import stats
from ductjax.engine import programs
from ductjax.model import metrics as M
from ductjax.model.config import StudyError, load_study
from ductjax.store import ResultsError, open_results

#: The extra metric: mean e_pos over the control steps [m].
POS_MEAN = M.Metric(
    "pos_mean",
    "m",
    "mean position error e_pos over the control steps",
    update=lambda s, x: s + x.e_pos,
    finish=lambda s, w: s / w.n,
)


@contextlib.contextmanager
def declared(monkeypatch, metric: M.Metric, at: int):
    """``metric`` declared at position ``at`` of ``metrics.METRICS`` for the block.

    The registry is read when a program is traced; the programs this process compiled before
    were traced with the list of then, so the block starts (and ends) with no compiled
    program kept in memory (the executable store is keyed by the program's text)."""
    with monkeypatch.context() as mp:
        mp.setattr(M, "METRICS", M.METRICS[:at] + (metric,) + M.METRICS[at:])
        mp.setattr(programs, "_PROGRAMS", {})
        jax.clear_caches()
        try:
            yield
        finally:
            jax.clear_caches()


def _datasets(path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path) as f:
        f.visititems(
            lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None
        )
    return out


def _summaries(path) -> dict[str, dict]:
    out = {}
    with h5py.File(path) as f:
        f["summary"].visititems(lambda k, v: out.__setitem__(k, dict(v.attrs)))
    return out


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "fc":
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return np.array_equal(a, b)


@pytest.fixture(scope="module")
def study():
    # every control step recorded, so that /traces gives e_pos at each k for a reference
    return {
        "study": {
            "name": "registry",
            "n_samples": 8,
            "chunk_size": 8,
            "trace_samples": 2,
            "trace_every": 1,
        },
        "time": {"horizon": 2.0},
    }


def test_a_metric_declared_once_reaches_every_consumer(study, tmp_path, monkeypatch):
    from ductjax.figures.report import render_html

    before = run_study(study, tmp_path / "before.h5", progress=False)
    # inserted first, not appended: its place in the list moves no other metric's bits
    with declared(monkeypatch, POS_MEAN, at=0):
        assert M.names()[0] == "pos_mean" and "pos_mean" in M.names(kind=M.VALUE)
        after = run_study(study, tmp_path / "after.h5", progress=False)
        r = open_results(after)
        page = render_html(r, [], "png")
        df = r.to_pandas()
        old = open_results(before)  # a file written before the metric existed
        old_page = render_html(old, [], "png")
        old_df = old.to_pandas()

    ctrls = r.controllers
    assert len(ctrls) >= 2
    # /metrics: the mean of e_pos over every control step, against the recorded signals
    for c in ctrls:
        got = r.metrics[c]["pos_mean"]
        assert got.shape == (8,) and got.dtype == np.float64
        tr = r.traces[c]
        e = np.sqrt(tr["ex"] ** 2 + tr["ey"] ** 2)  # [trace_samples, N]
        assert e.shape[1] == r.config.time.n_steps
        np.testing.assert_allclose(got[: len(e)], e.mean(axis=1), rtol=1e-12)
        with h5py.File(after) as f:
            assert f[f"metrics/{c}/pos_mean"].attrs["units"] == "m"
            assert "pos_mean" in f[f"nominal/{c}"].attrs
    # /summary and /summary/paired, on the metric's own (name-keyed) bootstrap stream
    seed = r.config.study.seed
    for ci, c in enumerate(ctrls):
        ok = r.metrics[c]["status"] == M.STATUS_OK
        rng = np.random.default_rng([seed, ci, M.stream("pos_mean")])
        want = stats.summarize(r.metrics[c]["pos_mean"], ok, rng)
        assert {k: r.summary[c]["pos_mean"][k] for k in want} == pytest.approx(want, rel=0)
    for c in ctrls[1:]:
        assert r.paired[c]["pos_mean"]["n_ok"] > 0
    # the report: the summary, the nominal and each paired table have its row
    assert page.count('<td class="name">pos_mean [mm]</td>') == 2 + len(ctrls) - 1
    # to_pandas: a column of its values, with its unit
    assert df.attrs["units"]["pos_mean"] == "m"
    for c in ctrls:
        np.testing.assert_array_equal(
            df[df["controller"] == c]["pos_mean"].to_numpy(), r.metrics[c]["pos_mean"]
        )

    # every dataset and every summary statistic of the study without it: the same bits
    a, b = _datasets(before), _datasets(after)
    assert set(b) - set(a) == {f"metrics/{c}/pos_mean" for c in ctrls}
    assert all(_same(a[k], b[k]) for k in a), [k for k in a if not _same(a[k], b[k])]
    sa, sb = _summaries(before), _summaries(after)
    assert set(sb) - set(sa) == {f"{c}/pos_mean" for c in ctrls} | {
        f"paired/{c}/pos_mean" for c in ctrls[1:]
    }
    for k, attrs in sa.items():
        assert sb[k].keys() == attrs.keys(), k
        assert all(_same(attrs[s], sb[k][s]) for s in attrs), k

    # the file from before reads with the metric absent: no column, no row, no error
    assert "pos_mean" not in old.metrics[ctrls[0]] and "pos_mean" not in old_df.columns
    assert "pos_mean" not in old_page and "pos_rms" in old_page


def test_the_study_file_takes_a_declared_metric(monkeypatch):
    doc = {
        "study": {
            "name": "req",
            "n_samples": 4,
            "stop_when": {"metric": "pos_mean", "ci_halfwidth": 0.1},
        },
        "requirements": {"pos_mean": 0.05},
    }
    with pytest.raises(StudyError, match="pos_mean: unknown"):
        load_study(doc)
    with declared(monkeypatch, POS_MEAN, at=len(M.METRICS)):
        cfg = load_study(doc)
    assert cfg.requirements.limits == (("pos_mean", 0.05),)
    assert cfg.study.stop_when.name == "pos_mean"


def test_bootstrap_streams_are_pinned_by_name():
    # the streams of the metrics of today: their index in METRICS of before this registry,
    # so that every committed /summary keeps its bits
    assert [M.stream(n) for n in M.STREAM_ORDER] == list(range(10))
    assert set(M.STREAM_ORDER) == set(M.names(kind=M.VALUE))
    # a new metric's stream depends on its name only, and meets no pinned one
    assert M.stream("pos_mean") == M.stream("pos_mean") >= 2**32
    assert M.stream("pos_mean") != M.stream("pos_median")


def test_a_file_without_a_declared_metric_reads_and_one_without_status_does_not(
    tmp_path, committed
):
    from ductjax.figures.report import render_html

    path = tmp_path / "old.h5"
    shutil.copy(committed("results/paper_mc/paper_mc.h5"), path)
    with h5py.File(path, "r+") as f:  # as if pos_final had not existed when it was written
        ctrls = list(f["metrics"])
        for c in ctrls:
            del f[f"metrics/{c}/pos_final"], f[f"summary/{c}/pos_final"]
            del f[f"nominal/{c}"].attrs["pos_final"]
        for c in f["summary/paired"]:
            del f[f"summary/paired/{c}/pos_final"]
    r = open_results(path)
    assert all("pos_final" not in r.metrics[c] and "pos_rms" in r.metrics[c] for c in ctrls)
    assert "pos_final" not in r.to_pandas().columns
    page = render_html(r, [], "png")
    # the Monte Carlo summary table (the analysis groups' own tables keep what they stored)
    table = page[page.index("Monte Carlo summary") :]
    table = table[: table.index("</table>")]
    assert '<td class="name">pos_final [mm]</td>' not in table
    assert '<td class="name">pos_max [mm]</td>' in table

    with h5py.File(path, "r+") as f:
        del f[f"metrics/{ctrls[0]}/status"]
    with pytest.raises(ResultsError, match=rf"/metrics/{ctrls[0]}/status is missing"):
        open_results(path)


def test_metrics_is_a_pytree_record_in_registry_order():
    m = M.Metrics({n: float(i) for i, n in enumerate(M.names())})
    assert m._fields == M.names() and m.pos_max == m["pos_max"] == m[1] == 1.0
    assert tuple(m) == tuple(m._asdict().values()) and len(m) == len(M.names())
    leaves, tree = jax.tree_util.tree_flatten(m)
    assert leaves == list(range(len(M.names())))
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert type(back) is M.Metrics and back._asdict() == m._asdict()
    assert m._replace(pos_max=5.0).pos_max == 5.0 and m.pos_max == 1.0
    with pytest.raises(ValueError, match="no metrics"):
        m._replace(nope=1.0)
    with pytest.raises(AttributeError):
        m.nope  # noqa: B018
    with pytest.raises(AttributeError, match="immutable"):
        m.pos_max = 2.0
    with pytest.raises(KeyError, match="unknown metric 'nope'"):
        M.metric("nope")
