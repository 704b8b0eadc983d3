"""Results.to_pandas and Results.to_xarray against the HDF5 arrays they are read from.

The reference is the file itself, read here with h5py: every value, unit and time must come
through unchanged, on every committed results file.
"""

import importlib.util
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from ductjax.commands import _EXTRA_OF
from ductjax.store import ResultsError, open_results

ROOT = Path(__file__).resolve().parents[1]
# every committed results file, and a schema-1 file as version 0.1 wrote it; paths relative
# to the repository root, read through the `committed` fixture (as committed, whatever the
# README's commands have since done to the working tree)
COMMITTED = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "results").glob("*/*.h5")) + [
    "tests/data/schema1_paper_nominal_mc.h5"
]
HAVE_ANALYSIS = all(importlib.util.find_spec(m) for m in ("pandas", "xarray"))
needs_analysis = pytest.mark.skipif(
    not HAVE_ANALYSIS, reason="the 'analysis' extra (pandas, xarray) is not installed"
)
every_committed = pytest.mark.parametrize("rel", COMMITTED, ids=lambda p: Path(p).name)


def _h5(path: Path) -> dict:
    """The Monte Carlo part of a results file, read straight from HDF5."""
    with h5py.File(path, "r") as f:

        def read(name):
            return {k: (v[()], dict(v.attrs)) for k, v in f[name].items()} if name in f else {}

        return {
            "n": int(f.attrs["n_samples"]),
            "samples": read("samples"),
            "metrics": {c: read(f"metrics/{c}") for c in f.get("metrics", {})},
            "errors": {c: f[f"errors/{c}/e_pos"][()] for c in f.get("errors", {})},
            "t": {c: f[f"traces/{c}/t"][()] for c in f.get("traces", {})},
            "nominal_t": {c: f[f"nominal/{c}/t"][()] for c in f.get("nominal", {})},
        }


def test_every_committed_kind_of_file_is_covered():
    # Monte Carlo with errors and parameters, nominal only, and no /samples and no /errors.
    names = {Path(p).name for p in COMMITTED}
    assert {"paper.h5", "paper_mc.h5", "paper_nominal_mc.h5"} <= names


@needs_analysis
@every_committed
def test_to_pandas_equals_the_h5_arrays(rel, committed):
    path = committed(rel)
    ref = _h5(path)
    df = open_results(path).to_pandas()
    ctrls = list(ref["metrics"])
    metric_names = list(next(iter(ref["metrics"].values()), {}))

    assert len(df) == ref["n"] * len(ctrls)
    assert df.columns.is_unique
    assert {"sample", "controller", *ref["samples"], *metric_names} <= set(df.columns)
    assert sorted(df["controller"].unique()) == sorted(ctrls)
    for c in ctrls:
        rows = df[df["controller"] == c]
        np.testing.assert_array_equal(rows["sample"].to_numpy(), np.arange(ref["n"]))
        for p, (v, _) in ref["samples"].items():
            np.testing.assert_array_equal(rows[p].to_numpy(), v)
        for m, (v, _) in ref["metrics"][c].items():
            np.testing.assert_array_equal(rows[m].to_numpy(), v)
        assert rows["status"].dtype == np.int8
    # units and distributions: those the file stores on each dataset
    for p, (_, attrs) in ref["samples"].items():
        assert df.attrs["units"][p] == attrs["units"]
        assert df.attrs["distributions"][p] == attrs["distribution"]
    for c in ctrls:
        for m, (_, attrs) in ref["metrics"][c].items():
            assert df.attrs["units"][m] == attrs["units"]


@needs_analysis
@every_committed
def test_to_xarray_equals_the_h5_arrays(rel, committed):
    path = committed(rel)
    ref = _h5(path)
    res = open_results(path)
    ds = res.to_xarray()
    ctrls = list(ref["metrics"])

    assert ds.sizes["sample"] == ref["n"]
    np.testing.assert_array_equal(ds["sample"].values, np.arange(ref["n"]))
    for p, (v, attrs) in ref["samples"].items():
        assert ds[p].dims == ("sample",)
        np.testing.assert_array_equal(ds[p].values, v)
        assert ds[p].attrs["units"] == attrs["units"]
        assert ds[p].attrs["distribution"] == attrs["distribution"]
    for c in ctrls:
        for m, (v, attrs) in ref["metrics"][c].items():
            assert ds[m].dims == ("controller", "sample")
            np.testing.assert_array_equal(ds[m].sel(controller=c).values, v)
            assert ds[m].attrs["units"] == attrs["units"]
    if ctrls:
        assert ds["status"].dtype == np.int8

    if not ref["errors"]:
        assert "e_pos" not in ds and "time" not in ds.dims
        return
    assert ds["e_pos"].dims == ("controller", "sample", "time")
    assert ds["e_pos"].dtype == np.float32 and ds["e_pos"].attrs["units"] == "m"
    for c, e in ref["errors"].items():
        np.testing.assert_array_equal(ds["e_pos"].sel(controller=c).values, e)
        np.testing.assert_array_equal(ds["e_pos"].sel(controller=c).values, res.errors[c])
    # the time coordinate is that of the stored traces (every trace_every-th control period)
    assert ds["time"].attrs["units"] == "s"
    for t in ref["t"].values():
        np.testing.assert_array_equal(ds["time"].values, t[0])
    cfg = res.config
    np.testing.assert_allclose(
        np.diff(ds["time"].values), cfg.time.control_dt * cfg.study.trace_every, rtol=1e-12
    )


@needs_analysis
def test_nominal_only_file_gives_the_columns_and_no_rows(committed):
    res = open_results(committed("results/paper/paper.h5"))
    df = res.to_pandas()
    assert len(df) == 0
    assert {"sample", "controller", "pos_rms", "status"} <= set(df.columns)
    assert df["status"].dtype == np.int8
    ds = res.to_xarray()
    assert ds.sizes["sample"] == 0 and "e_pos" not in ds


def _copy(src: Path, dst: Path, edit) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "a") as f:
        edit(f)
    return dst


@needs_analysis
def test_time_coordinate_rebuilt_from_the_config_without_a_nominal_run(tmp_path, committed):
    src = committed("results/paper_mc/paper_mc.h5")
    path = _copy(src, tmp_path / "no_nominal.h5", lambda f: f.__delitem__("nominal"))
    ds = open_results(path).to_xarray()
    np.testing.assert_allclose(
        ds["time"].values, _h5(src)["t"]["backstepping"][0], rtol=0, atol=1e-12
    )


@needs_analysis
def test_does_not_read_the_paired_summary(tmp_path, committed):
    # /summary/paired changes layout between schema versions; the tables must not need it.
    src = committed("results/paper_mc/paper_mc.h5")
    path = _copy(src, tmp_path / "no_paired.h5", lambda f: f.__delitem__("summary/paired"))
    ref = open_results(src)
    res = open_results(path)
    assert res.to_pandas().equals(ref.to_pandas())
    assert res.to_xarray().identical(ref.to_xarray().assign_attrs(source=str(path)))


@needs_analysis
def test_schema_2_file(tmp_path, committed):
    # ductjax-study/2 differs from /1 only in the layout of /summary/paired.
    def to_v2(f):
        f.attrs["schema"] = "ductjax-study/2"
        del f["summary/paired"]

    src = committed("results/paper_mc/paper_mc.h5")
    path = _copy(src, tmp_path / "v2.h5", to_v2)
    try:
        res = open_results(path)
    except ResultsError as exc:
        if "schema" not in str(exc):
            raise
        pytest.skip(f"this version of open_results does not read ductjax-study/2: {exc}")
    ref = _h5(src)
    df = res.to_pandas()
    assert len(df) == ref["n"] * len(ref["metrics"])
    np.testing.assert_array_equal(
        res.to_xarray()["e_pos"].sel(controller="backstepping").values,
        ref["errors"]["backstepping"],
    )


@needs_analysis
def test_disagreeing_lengths_are_an_error(tmp_path, committed):
    def cut(f):
        v = f["samples/mu_x"][:10]
        del f["samples/mu_x"]
        f["samples/mu_x"] = v

    path = _copy(committed("results/paper_mc/paper_mc.h5"), tmp_path / "cut.h5", cut)
    # open_results checks every per-sample array against n_samples before any table is made
    with pytest.raises(ResultsError, match=r"samples/mu_x has shape \(10,\), expected \(1000,\)"):
        open_results(path)


@pytest.mark.parametrize("module, method", [("pandas", "to_pandas"), ("xarray", "to_xarray")])
def test_a_missing_package_names_the_extra(monkeypatch, module, method, committed):
    res = open_results(committed("results/paper_nominal_mc/paper_nominal_mc.h5"))
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'ductjax\[analysis\]'") as exc:
        getattr(res, method)()
    assert exc.value.name == module
    assert _EXTRA_OF[module] == "analysis"  # what the CLI prints for it


@needs_analysis
def test_controllers_come_in_study_order_not_by_name(tmp_path):
    # HDF5 lists /metrics by name; a study whose baseline sorts last must still come first.
    src = ROOT / "results/paper_mc/paper_mc.h5"
    order = ["backstepping_ipd", "backstepping"]

    def reverse(f):
        f.attrs["controllers"] = np.array(order, dtype=h5py.string_dtype())
        f.attrs["controller_labels"] = np.array(order, dtype=h5py.string_dtype())
        f.attrs["config"] = f.attrs["config"].replace(
            'controllers = ["backstepping", "backstepping_ipd"]',
            'controllers = ["backstepping_ipd", "backstepping"]',
        )

    path = _copy(src, tmp_path / "reversed.h5", reverse)
    res = open_results(path)
    assert list(res.controllers) == order and sorted(res.metrics) == sorted(order)
    df = res.to_pandas()
    assert list(dict.fromkeys(df["controller"])) == order
    n = int(res.attrs["n_samples"])
    np.testing.assert_array_equal(
        df["pos_rms"].to_numpy()[:n], _h5(src)["metrics"]["backstepping_ipd"]["pos_rms"][0]
    )
    ds = res.to_xarray()
    assert list(ds["controller"].values) == order
    np.testing.assert_array_equal(ds["e_pos"].values[0], res.errors["backstepping_ipd"])
