"""The distributions of ``[uncertainty]`` (docs/model.md §8, §15): every sampling mode draws
every distribution inside its support and with its law (Kolmogorov-Smirnov against scipy)."""

import numpy as np
import pytest
from scipy import stats

from ductjax import montecarlo as mc
from ductjax.config import load_study

#: (parameter, study-file entry, the scipy law it must follow)
CASES = {
    "uniform": ("mu_x", {"uniform": [0.05, 0.15]}, stats.uniform(0.05, 0.1)),
    "normal": ("arm_phase", {"normal": [1.0, 2.0]}, stats.norm(1.0, 2.0)),
    # the defect's study: a Sobol study drew 80% of these masses outside [0.9, 1.1]
    "truncated_normal": (
        "mass",
        {"truncated_normal": [1.0, 0.5, 0.9, 1.1]},
        stats.truncnorm(-0.2, 0.2, loc=1.0, scale=0.5),
    ),
    "truncated_normal, upper tail": (
        "arm_phase",
        {"truncated_normal": [0.0, 1.0, 3.0, 4.0]},
        stats.truncnorm(3.0, 4.0),
    ),
    "truncated_normal, lower tail": (
        "arm_phase",
        {"truncated_normal": [0.0, 1.0, -6.0, -5.0]},
        stats.truncnorm(-6.0, -5.0),
    ),
}


def _study(case: str, sampling: str):
    name, spec, law = CASES[case]
    cfg = load_study({"study": {"sampling": sampling}, "uncertainty": {name: spec}})
    return cfg, name, law


@pytest.mark.parametrize("sampling", ["random", "sobol"])
@pytest.mark.parametrize("case", list(CASES))
def test_every_sampling_mode_draws_inside_the_support(case, sampling):
    cfg, name, law = _study(case, sampling)
    x = mc.draw_samples(cfg, np.arange(64))[name]
    lo, hi = law.support()
    assert np.all(np.isfinite(x)) and np.all((x >= lo) & (x <= hi)), (x.min(), x.max())


@pytest.mark.parametrize("case", list(CASES))
def test_sobol_marginals_follow_scipy(case):
    cfg, name, law = _study(case, "sobol")
    x = mc.draw_samples(cfg, np.arange(4096))[name]
    assert stats.kstest(x, law.cdf).pvalue > 0.01
