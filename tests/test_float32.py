"""float32 mode (``[study] dtype = "float32"``) against float64 on the paper study."""

import numpy as np
import pytest

import ductjax
from ductjax.engine import montecarlo as mc
from ductjax.model.controllers import CONTROLLERS
from ductjax.model.metrics import STATUS_OK

# Stated tolerance: over the full 60 s paper study, every sample's float32 pos_rms is within
# 1% of float64's (measured on 64 samples: median 1e-5, max 6e-4 relative), and the other
# tracking metrics within 2%.
POS_RMS_TOL = 0.01
OTHER_TOL = 0.02


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_float32_metrics_drift_less_than_stated(controller):
    out = {}
    for dtype in ("float64", "float32"):
        cfg = ductjax.load_study({"study": {"dtype": dtype, "n_samples": 16}})
        out[dtype], _ = mc.run_samples(cfg, controller, np.arange(16))
    assert out["float32"]["pos_rms"].dtype == np.float32
    assert np.all(out["float32"]["status"] == STATUS_OK)

    def rel(k):
        return np.abs(out["float32"][k] - out["float64"][k]) / np.abs(out["float64"][k])

    assert rel("pos_rms").max() < POS_RMS_TOL
    for k in ("pos_max", "pos_ss", "heading_rms", "vel_rms", "effort", "tau_peak"):
        assert rel(k).max() < OTHER_TOL, k
