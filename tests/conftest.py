import jax
import pytest

import ductjax  # noqa: F401  (turns on float64)

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def short_study():
    """A 5-second study dict: small enough to compile and run in seconds."""

    def make(**study):
        return {
            "study": {"name": "short", "n_samples": 12, "chunk_size": 5, "trace_samples": 2,
                      "trace_every": 10} | study,
            "time": {"horizon": 5.0},
        }

    return make
