"""The distributions of ``[uncertainty]`` (docs/model.md §8, §15): every sampling mode draws
every distribution inside its support and with its law (Kolmogorov-Smirnov against scipy)."""

import numpy as np
import pytest
from scipy import stats

from ductjax.engine import montecarlo as mc
from ductjax.model.config import StudyError, load_study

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
    "lognormal": ("mass", {"lognormal": [2.0, 0.25]}, stats.lognorm(0.25, scale=np.exp(2.0))),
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


@pytest.mark.parametrize("sampling", ["random", "sobol"])
@pytest.mark.parametrize("case", list(CASES))
def test_the_draws_follow_scipy(case, sampling):
    cfg, name, law = _study(case, sampling)
    x = mc.draw_samples(cfg, np.arange(4096))[name]
    assert stats.kstest(x, law.cdf).pvalue > 0.01


# ----------------------------------------------------------------------------------------
# The draws of existing studies, bitwise those of the code before the distribution objects:
# recomputed here from their formulas (docs/model.md §8, §15), not from ductjax's classes

ALL = {
    "mu_x": {"uniform": [0.05, 0.15]},
    "arm_phase": {"normal": [1.0, 2.0]},
    "mass": {"truncated_normal": [1.0, 0.5, 0.9, 1.1]},
    "tool_mass": {"truncated_normal": [0.0, 1.0, 3.0, 4.0]},  # the upper tail: mirrored
    "cm_offset": {"truncated_normal": [0.0, 0.01, -0.06, -0.05]},  # the lower tail
}


def _formula(kind: str, numbers: list, u, xp, special):
    """A distribution's value of a uniform u (the normal's: of a standard normal u)."""
    if kind == "uniform":
        return numbers[0] + (numbers[1] - numbers[0]) * u
    if kind == "normal":
        return numbers[0] + numbers[1] * u
    mean, std, lo, hi = numbers
    alpha, beta = (lo - mean) / std, (hi - mean) / std
    sign = 1.0
    if alpha > 0:
        alpha, beta, sign, u = -beta, -alpha, -1.0, 1.0 - u
    pa, pb = special.ndtr(alpha), special.ndtr(beta)
    return xp.clip(mean + sign * std * special.ndtri(pa + u * (pb - pa)), lo, hi)


def test_random_and_sobol_draws_are_bitwise_their_formulas():
    import jax
    import jax.numpy as jnp
    import jax.scipy.special as jsp
    from scipy import special

    from ductjax.engine import qmc
    from ductjax.model.params import STREAM_ORDER

    n, seed = 64, 5
    cfg = load_study({"study": {"seed": seed}, "uncertainty": ALL})

    @jax.jit
    def reference(idx):  # the engine's program: keys by sample, padded to 256 samples
        root = jax.random.key(np.int64(seed))
        pk = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(root, i))[0])(idx)
        out = {}
        for name, spec in ALL.items():
            ((kind, numbers),) = spec.items()
            j = STREAM_ORDER.index(name)
            ks = jax.vmap(lambda k, j=j: jax.random.fold_in(k, j))(pk)
            draw = jax.random.normal if kind == "normal" else jax.random.uniform
            u = jax.vmap(lambda k, draw=draw: draw(k, (), jnp.float64))(ks)
            out[name] = _formula(kind, numbers, u, jnp, jsp)
        return out

    got = mc.draw_samples(cfg, np.arange(n))
    want = reference(np.arange(256, dtype=np.uint32) % n)
    for name in ALL:
        np.testing.assert_array_equal(got[name], np.asarray(want[name])[:n], err_msg=name)

    sobol = load_study({"study": {"seed": seed, "sampling": "sobol"}, "uncertainty": ALL})
    got = qmc.sobol_draws(sobol, np.arange(n))
    names = sorted(ALL, key=STREAM_ORDER.index)  # the points' columns: the canonical order
    u = qmc.sobol_points(seed, sobol.study.qmc_replicates, len(names), indices=np.arange(n))
    for j, name in enumerate(names):
        ((kind, numbers),) = ALL[name].items()
        x = special.ndtri(u[:, j]) if kind == "normal" else u[:, j]
        want = _formula(kind, numbers, x, np, special)
        np.testing.assert_array_equal(got[name], want, err_msg=name)


# ----------------------------------------------------------------------------------------
# The objects themselves


def _objects():
    from ductjax.model.distributions import LogNormal, Normal, TruncatedNormal, Uniform

    return {
        "uniform": (Uniform(0.05, 0.15), stats.uniform(0.05, 0.1)),
        "normal": (Normal(1.0, 2.0), stats.norm(1.0, 2.0)),
        "truncated_normal": (
            TruncatedNormal(1.0, 0.5, 0.9, 1.1),
            stats.truncnorm(-0.2, 0.2, loc=1.0, scale=0.5),
        ),
        "truncated_normal, upper tail": (
            TruncatedNormal(0.0, 1.0, 3.0, 4.0),
            stats.truncnorm(3.0, 4.0),
        ),
        "truncated_normal, lower tail": (
            TruncatedNormal(0.0, 1.0, -6.0, -5.0),
            stats.truncnorm(-6.0, -5.0),
        ),
        "lognormal": (LogNormal(2.0, 0.25), stats.lognorm(0.25, scale=np.exp(2.0))),
    }


@pytest.mark.parametrize("case", list(CASES))
def test_the_maps_are_scipys_and_invert_each_other(case):
    import jax.numpy as jnp

    dist, law = _objects()[case]
    u = np.linspace(0.001, 0.999, 101)
    z = stats.norm.ppf(u)
    np.testing.assert_allclose(dist.from_unit(u), law.ppf(u), rtol=1e-9, atol=1e-12)
    # the standard-normal map (rare): x = F⁻¹(Φ(z)), and back
    np.testing.assert_allclose(dist.from_standard(z), law.ppf(u), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dist.to_standard(law.ppf(u)), z, rtol=1e-6, atol=1e-9)
    # NumPy in, NumPy out (the Sobol draws); JAX in, JAX out (the random draws), same values
    assert type(dist.from_unit(u)) is np.ndarray
    np.testing.assert_allclose(np.asarray(dist.from_unit(jnp.asarray(u))), dist.from_unit(u))
    np.testing.assert_allclose(dist.support, law.support(), rtol=1e-15)


def test_the_study_file_round_trips_through_the_objects():
    import tomllib

    from ductjax.model.distributions import DISTRIBUTIONS

    assert list(DISTRIBUTIONS)[:3] == ["uniform", "normal", "truncated_normal"]
    cfg = load_study({"uncertainty": ALL})
    for u in cfg.uncertainty:
        assert u.dist.toml() == ALL[u.name]
        ((kind, numbers),) = ALL[u.name].items()
        assert u.describe() == f"{kind}({', '.join(repr(float(x)) for x in numbers)})"
        assert type(u.dist) is DISTRIBUTIONS[kind]
    assert load_study(tomllib.loads(cfg.to_toml())) == cfg  # the resolved config's TOML


def test_the_box_and_nominal_keep_the_worst_case_rule():
    from ductjax.analysis.worstcase import support_box

    cfg = load_study(
        {
            "worst_case": {"sigma_box": 2.0},
            "platform": {"mu_x": 0.5},  # outside its uniform: the box's nominal is clipped in
            "uncertainty": {
                "mu_x": {"uniform": [0.05, 0.15]},
                "arm_phase": {"normal": [1.0, 0.25]},
                "mass": {"truncated_normal": [1.0, 0.5, 0.9, 1.9]},
            },
        }
    )
    box = support_box(cfg)
    assert box.names == ("mass", "mu_x", "arm_phase")
    np.testing.assert_array_equal(box.lo, [0.9, 0.05, 0.5])
    np.testing.assert_array_equal(box.hi, [1.9, 0.15, 1.5])
    np.testing.assert_array_equal(box.nominal, [1.0, 0.15, 1.0])


# ----------------------------------------------------------------------------------------
# A new distribution is one class: a lognormal study through every consumer

LOGNORMAL = """
[study]
name = "ln"
n_samples = 8
chunk_size = 8
controllers = ["backstepping_ipd"]
trace_samples = 0
store_errors = false
sampling = "{sampling}"
qmc_replicates = 2
[time]
horizon = 1.0
control_dt = 0.02
substeps = 2
[uncertainty]
mass = {{ lognormal = [2.0, 0.05] }}
mu_y = {{ uniform = [0.3, 0.7] }}
[requirements]
pos_max = 0.015
[rare]
n_per_level = 20
max_levels = 2
[worst_case]
n_starts = 2
steps = 1
n_disturbances = 1
"""


def test_a_lognormal_study_runs_through_every_consumer(tmp_path, capsys):
    import h5py

    from ductjax.analysis.gsa import sobol_problem
    from ductjax.analysis.worstcase import support_box
    from ductjax.commands import main

    law = stats.lognorm(0.05, scale=np.exp(2.0))
    for sampling in ("random", "sobol"):
        toml = tmp_path / f"{sampling}.toml"
        toml.write_text(LOGNORMAL.format(sampling=sampling))
        out = tmp_path / f"{sampling}.h5"
        assert main(["run", str(toml), "--out", str(out), "--no-report", "--quiet"]) == 0
        with h5py.File(out) as f:
            x = f["samples/mass"][()]
            assert f["samples/mass"].attrs["distribution"] == "lognormal(2.0, 0.05)"
        assert np.all(x > 0) and stats.kstest(x, law.cdf).pvalue > 0.01
    cfg = load_study(toml)
    assert main(["rare", str(toml), "--out", str(out), "--quiet"]) == 0
    assert main(["worst-case", str(toml), "--out", str(out), "--quiet"]) == 0
    box = support_box(cfg)  # mass: e^(2 ± 3 · 0.05) (sigma_box = 3), about the median e^2
    np.testing.assert_allclose(box.lo[0], law.ppf(stats.norm.cdf(-3)), rtol=1e-12)
    np.testing.assert_allclose(box.hi[0], law.ppf(stats.norm.cdf(3)), rtol=1e-12)
    assert box.nominal[0] == law.median()
    with h5py.File(out) as f:
        rare = f["rare/backstepping_ipd"]
        rare_mass, rare_z = rare["failing_params/mass"][()], rare["failing_z"][()]
        assert rare.attrs["n_levels"] == 2  # a level of Markov chains in z, mapped to mass
        worst = f["worst_case/backstepping_ipd/params"].attrs["mass"]
    assert len(rare_mass) > 0 and np.all(rare_mass > 0)
    np.testing.assert_allclose(rare_mass, law.ppf(stats.norm.cdf(rare_z[:, 0])), rtol=1e-12)
    assert box.lo[0] <= worst <= box.hi[0]
    capsys.readouterr()
    problem, fixed = sobol_problem(cfg.uncertainty)  # gsa's Saltelli design: SALib's lognorm
    assert problem["dists"] == ["lognorm", "unif"] and problem["bounds"][0] == [2.0, 0.05]


@pytest.mark.parametrize(
    "uncertainty, words",
    [
        ({"mass": {"lognormal": [0.0, -1.0]}}, "mass: lognormal sigma must be >= 0, got -1.0"),
        ({"mass": {"lognormal": [695.0, 1.0]}}, "underflow or overflow float64"),
        ({"mass": {"lognormal": [0.0]}}, "lognormal expects [mu, sigma]"),
        ({"cm_offset": {"lognormal": [-5.0, 0.1]}}, "half the smallest track"),
    ],
)
def test_lognormal_numbers_and_bounds_are_checked(uncertainty, words):
    from ductjax.model.config import StudyError

    with pytest.raises(StudyError) as exc:
        load_study({"uncertainty": uncertainty})
    assert words in str(exc.value)
    # and where every value it draws keeps the bound, it loads
    assert load_study({"uncertainty": {"mass": {"lognormal": [0.0, 1.0]}}})


# --- a new distribution is one class (docs/architecture.md, "Where a new piece goes") ---


@pytest.fixture
def triangular():
    """A ``Triangular`` kind defined here, as a user would add it to distributions.py: one
    class, no other edit; removed from the registry afterwards."""
    import dataclasses
    from typing import ClassVar

    from ductjax.model import distributions as D

    @dataclasses.dataclass(frozen=True)
    class Triangular(D.Distribution):
        """``{ triangular = [lo, hi, c] }``, the peak at lo + c (hi - lo), c in [0, 1]."""

        kind: ClassVar[str] = "triangular"
        form: ClassVar[str] = "[lo, hi, c]"
        lo: float
        hi: float
        c: float

        def check(self) -> None:
            if not (self.lo < self.hi and 0.0 <= self.c <= 1.0):
                raise ValueError(f"triangular needs lo < hi and 0 <= c <= 1, got {self.numbers}")

        @property
        def support(self) -> tuple[float, float]:
            return self.lo, self.hi

        def nominal(self, default: float) -> float:
            return self.lo + self.c * (self.hi - self.lo)

        def box(self, sigma_box: float) -> tuple[float, float]:
            return self.lo, self.hi

        def salib(self) -> tuple[str, list[float]]:
            return "triang", [self.lo, self.hi, self.c]

        def from_unit(self, u):
            xp = D._ops(u)[0]
            w, c = self.hi - self.lo, self.c
            left = self.lo + w * xp.sqrt(u * c)
            right = self.hi - w * xp.sqrt((1.0 - u) * (1.0 - c))
            return xp.where(u < c, left, right)

        def to_standard(self, x):
            xp, special = D._ops(x)
            w, c = self.hi - self.lo, self.c
            s = (x - self.lo) / w
            cdf = xp.where(s < c, s * s / c, 1.0 - (1.0 - s) ** 2 / (1.0 - c))
            return special.ndtri(cdf)

    yield Triangular
    del D.DISTRIBUTIONS["triangular"]


def test_a_new_distribution_is_one_class(triangular):
    """Defined once, the new kind is accepted by the study file, drawn inside its support by
    the random and the Sobol draws with scipy's law, mapped to and from rare's standard
    normal space, boxed for the worst-case search and handed to SALib."""
    from ductjax.analysis.gsa import sobol_problem
    from ductjax.analysis.worstcase import support_box
    from ductjax.engine import montecarlo as mc

    law = stats.triang(0.25, loc=0.3, scale=0.4)
    for sampling in ("random", "sobol"):
        cfg = load_study(
            {
                "study": {"n_samples": 512, "sampling": sampling, "qmc_replicates": 2},
                "uncertainty": {"mu_y": {"triangular": [0.3, 0.7, 0.25]}},
            }
        )
        x = np.asarray(mc.draw_samples(cfg, np.arange(512))["mu_y"])
        assert np.all((x >= 0.3) & (x <= 0.7)), sampling
        assert stats.kstest(x, law.cdf).pvalue > 0.01, sampling
    (u,) = cfg.uncertainty
    assert type(u.dist) is triangular and u.dist.describe() == "triangular(0.3, 0.7, 0.25)"
    z = np.linspace(-3, 3, 13)
    np.testing.assert_allclose(u.dist.from_standard(z), law.ppf(stats.norm.cdf(z)), rtol=1e-12)
    np.testing.assert_allclose(u.dist.to_standard(u.dist.from_standard(z)), z, atol=1e-9)
    box = support_box(cfg)
    np.testing.assert_allclose([box.lo[0], box.hi[0], box.nominal[0]], [0.3, 0.7, 0.4], rtol=1e-15)
    problem, _ = sobol_problem(cfg.uncertainty)
    assert problem["dists"] == ["triang"] and problem["bounds"] == [[0.3, 0.7, 0.25]]
    with pytest.raises(StudyError, match=r"mu_y: .*triangular needs lo < hi"):
        load_study({"uncertainty": {"mu_y": {"triangular": [0.7, 0.3, 0.5]}}})


def test_a_new_range_of_a_run_time_kind_compiles_no_draws_program(monkeypatch):
    """Uniform, normal and lognormal numbers are run-time values of the random-draws program:
    another range of the same kinds runs the program made for the first, with the new
    numbers (the same unit draws mapped to the new range), while another truncated normal
    range is another program (its numbers are constants of it)."""
    from ductjax.engine import programs
    from ductjax.model import distributions as D
    from ductjax.model.config import Uncertain

    def study(lo, hi, mean, std, mu, sigma, tn):
        return (
            Uncertain("mu_y", D.Uniform(lo, hi)),
            Uncertain("mass", D.Normal(mean, std)),
            Uncertain("mu_x", D.LogNormal(mu, sigma)),
            Uncertain("arm_length", D.TruncatedNormal(*tn)),
        )

    made = []  # programs new to this process: traced, or found in the executable store
    first_seen = programs._compile_first

    def seeing(prog, jitted, tag, *args):
        made.append(tag)
        return first_seen(prog, jitted, tag, *args)

    monkeypatch.setattr(programs, "_compile_first", seeing)
    tn = (0.2, 0.03, 0.15, 0.25)
    idx = np.arange(40)
    a = mc._keys_and_draws(5, idx, study(0.3, 0.7, 1.0, 0.05, -2.3, 0.3, tn))[2]
    made.clear()  # the first study's program may be this process's already
    b = mc._keys_and_draws(5, idx, study(0.1, 0.2, 2.0, 0.5, -1.0, 0.1, tn))[2]
    assert made == []
    # the same unit / standard draws, mapped to the second study's numbers
    u = (a["mu_y"] - 0.3) / 0.4
    np.testing.assert_allclose(b["mu_y"], 0.1 + 0.1 * u, rtol=1e-13)
    z = (a["mass"] - 1.0) / 0.05
    np.testing.assert_allclose(b["mass"], 2.0 + 0.5 * z, rtol=1e-12)
    z = (np.log(a["mu_x"]) + 2.3) / 0.3
    np.testing.assert_allclose(b["mu_x"], np.exp(-1.0 + 0.1 * z), rtol=1e-12)
    assert np.array_equal(a["arm_length"], b["arm_length"])  # the same truncated normal
    mc._keys_and_draws(5, idx, study(0.3, 0.7, 1.0, 0.05, -2.3, 0.3, (0.2, 0.03, 0.1, 0.3)))
    assert made == ["draws"]


def test_no_module_but_distributions_compares_a_distribution_kind():
    """A distribution's kind is its class's fact: outside model/distributions.py no module
    compares a value with a kind's name (``u.dist == "uniform"``, ``kind in ("normal", …)``),
    the copy that drifts when a kind is added or a distribution becomes an object."""
    import ast
    from pathlib import Path

    import ductjax
    from ductjax.model.distributions import DISTRIBUTIONS

    kinds = set(DISTRIBUTIONS)
    root = Path(ductjax.__file__).parent
    found = []
    for path in sorted(root.rglob("*.py")):
        if path == root / "model" / "distributions.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Compare):
                continue
            for side in (node.left, *node.comparators):
                names = side.elts if isinstance(side, ast.Tuple | ast.List | ast.Set) else [side]
                if any(isinstance(n, ast.Constant) and n.value in kinds for n in names):
                    found.append(f"{path.relative_to(root)}:{node.lineno}")
    assert not found, found
