import pytest

import ductjax

# Importing ductjax configures nothing; the tests run as the command line does: float64 and
# one CPU device per core (several tests need 2 devices), set before any JAX operation.
ductjax.configure()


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
