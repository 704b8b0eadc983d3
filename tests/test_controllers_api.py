"""Controllers as objects: a user's controller named "module:attribute" in the study file,
any number of controllers with the first as the baseline, and the schema-2 paired layout."""

from __future__ import annotations

import itertools
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import ductjax
from ductjax.analysis import sensitivity as S
from ductjax.analysis.study import SUMMARY_METRICS, run_study, summarize_metrics
from ductjax.base import stats
from ductjax.commands import main as cli_main
from ductjax.commands.run import format_summary
from ductjax.figures.report import write_report
from ductjax.model.config import StudyError, load_study, study_from_toml_text

ROOT = Path(__file__).resolve().parents[1]
_ids = itertools.count()

# A clone of the built-in backstepping, assembled from its public parts; and the same law
# with an own gain, ``scale``, on the torque (scale = 1 gives the clone's numbers exactly).
CLONE = """
from ductjax import Controller
from ductjax.model.controllers.backstepping import backstepping_input, computed_torque


def init(params):
    return ()


def step(cstate, obs, ref, params):
    u, info, _ = backstepping_input(obs, ref, params.gains)
    return computed_torque(params.model, obs, u), cstate, info


def scaled_step(cstate, obs, ref, params):
    u, info, _ = backstepping_input(obs, ref, params.gains)
    return params.gains.scale * computed_torque(params.model, obs, u), cstate, info


GAINS = {"k1": 9.0, "k2": 40.0, "k3": 0.0, "k4": 20.0}
CLONE = Controller(name="my_bs", label="my clone", init=init, step=step, gains=GAINS)
SCALED = Controller(name="scaled_bs", label="scaled", init=init, step=scaled_step,
                    gains=GAINS | {"scale": 1.0})
NOT_A_CONTROLLER = 3
"""


def _module(tmp_path: Path) -> str:
    """Write the clone module into ``tmp_path`` under a fresh name; return that name."""
    name = f"user_ctrl_{next(_ids)}"
    (tmp_path / f"{name}.py").write_text(CLONE)
    return name


def _study(tmp_path: Path, controllers: list[str], extra: str = "", n: int = 8) -> Path:
    p = tmp_path / "study.toml"
    entries = ", ".join(f'"{c}"' for c in controllers)
    p.write_text(
        textwrap.dedent(f"""\
        [study]
        name = "api"
        n_samples = {n}
        chunk_size = {n}
        trace_samples = 1
        trace_every = 5
        controllers = [{entries}]
        out = "{tmp_path / "out" / "api.h5"}"
        [time]
        horizon = 1.0
        [gains]
        k1 = 7.0
        """)
        + extra
    )
    return p


def test_a_clone_loaded_as_module_attribute_gives_the_builtin_metrics_bitwise(tmp_path):
    """A controller is one file (docs/architecture.md, "Where a new piece goes"): the module
    below, outside the package, named "module:attribute" by the study file; the built-in
    registry is not edited."""
    from ductjax.model.controllers import CONTROLLERS

    registry = dict(CONTROLLERS)
    mod = _module(tmp_path)
    study = _study(tmp_path, ["backstepping", f"{mod}:CLONE", f"{mod}:SCALED"])
    assert not tmp_path.is_relative_to(Path(ductjax.__file__).parent)
    assert {p.name for p in tmp_path.iterdir()} == {f"{mod}.py", "study.toml"}
    cfg = load_study(study)
    assert cfg.controller_names == ("backstepping", "my_bs", "scaled_bs")
    assert cfg.gains_of("my_bs").k1 == 7.0  # a shared gain comes from [gains]
    assert cfg.gains_of("scaled_bs").names == ("k1", "k2", "k3", "k4", "scale")
    r = ductjax.open_results(run_study(cfg, progress=False))
    assert r.controllers == cfg.controller_names
    assert r.labels == {"backstepping": "backstepping", "my_bs": "my clone", "scaled_bs": "scaled"}
    for m, v in r.metrics["backstepping"].items():
        np.testing.assert_array_equal(r.metrics["my_bs"][m], v, err_msg=m)
        # a traced factor of 1 changes XLA's fusion, so only the last bits may differ
        np.testing.assert_allclose(r.metrics["scaled_bs"][m], v, rtol=1e-12, err_msg=m)
    np.testing.assert_array_equal(r.errors["my_bs"], r.errors["backstepping"])
    # identical controllers: every difference is 0, a tie, which is no win
    assert r.paired["my_bs"]["pos_rms"]["mean"] == 0.0
    assert r.paired["my_bs"]["pos_rms"]["win_rate"] == 0.0
    assert set(r.paired) == {"my_bs", "scaled_bs"}  # the baseline is compared with no one
    assert CONTROLLERS == registry  # the user's controllers were never registered


# slow: the default run must stay under 10 min with a cold compilation cache (README); the
# clone's forward bits are checked in the default run
@pytest.mark.slow
def test_a_clone_has_the_builtin_gradient_bitwise_and_own_gains_get_one(tmp_path):
    mod = _module(tmp_path)
    cfg = load_study(_study(tmp_path, ["backstepping", f"{mod}:CLONE", f"{mod}:SCALED"], n=3))
    out = {
        c: S.mean_and_grad(cfg, c, cfg.gains_of(c), n=3, metric="pos_rms")
        for c in cfg.controller_names
    }
    J, grad, n_ok, params = out["backstepping"]
    assert n_ok == 3 and np.all(grad != 0)
    J2, grad2, _, params2 = out["my_bs"]
    assert J2 == J
    np.testing.assert_array_equal(grad2, grad)
    for k in params:
        np.testing.assert_array_equal(params2[k], params[k])
    J3, grad3, _, _ = out["scaled_bs"]
    assert J3 == pytest.approx(J, rel=1e-12) and grad3.shape == (5,)
    np.testing.assert_allclose(grad3[:4], grad, rtol=1e-9)
    # grad reaches the own gain: compare with a central difference in scale
    h = 1e-5
    g = cfg.gains_of("scaled_bs")
    jp, jm = (
        S.mean_metric(
            cfg, "scaled_bs", g.replace([*g.values()[:4], 1.0 + s]), n=3, metric="pos_rms"
        )
        for s in (h, -h)
    )
    assert grad3[4] != 0 and abs((jp - jm) / (2 * h) - grad3[4]) < 1e-4 * abs(grad3[4])


def test_own_gains_come_from_their_table_and_the_config_round_trips(tmp_path):
    mod = _module(tmp_path)
    study = _study(tmp_path, ["backstepping", f"{mod}:SCALED"], "[gains.scaled_bs]\nscale = 0.5\n")
    cfg = load_study(study)
    assert cfg.gains_of("scaled_bs").scale == 0.5
    assert cfg.study.controller_path == str(tmp_path)
    assert cfg.tuning.controller == "scaled_bs"  # the [tuning] default: the last controller
    back = study_from_toml_text(cfg.to_toml(), import_controllers=True)
    assert back == cfg and back.fingerprint() == cfg.fingerprint()
    assert back.gains_of("scaled_bs").scale == 0.5


@pytest.mark.parametrize(
    "entry, extra, named",
    [
        ("no_such_module:CLONE", "", "no_such_module"),
        ("{mod}:NO_SUCH", "", "NO_SUCH"),
        ("{mod}:NOT_A_CONTROLLER", "", "not a ductjax.Controller"),
        ("backstepingg", "", "backstepingg"),
        ("{mod}:SCALED", "[gains.scaled_bs]\nscael = 2.0\n", "[gains.scaled_bs] scael"),
        ("{mod}:SCALED", "[gains.scaled_bs]\nk1 = 2.0\n", "[gains.scaled_bs] k1"),
        ("{mod}:SCALED", "[gains.nobody]\nscale = 2.0\n", "[gains.nobody]"),
        ("{mod}:CLONE", "[gains]\nkq = 2.0\n", "kq"),
        ("{mod}:CLONE", '[tuning]\ncontroller = "my_bss"\n', "my_bss"),
    ],
)
def test_a_misspelt_controller_or_gain_is_a_one_line_error(tmp_path, capsys, entry, extra, named):
    mod = _module(tmp_path)
    study = _study(tmp_path, ["backstepping", entry.format(mod=mod)], extra)
    if extra.startswith("[gains]"):  # a second [gains] table is not valid TOML: merge it
        study.write_text(
            study.read_text()
            .replace(extra, "")
            .replace("k1 = 7.0\n", "k1 = 7.0\n" + extra.split("\n", 1)[1])
        )
    with pytest.raises(StudyError, match=".*" + named.replace("[", r"\[").replace("]", r"\]")):
        load_study(study)
    assert cli_main(["run", str(study)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ductjax: error: ") and err.count("\n") == 1 and named in err
    assert not (tmp_path / "out").exists()


def test_a_controller_may_not_take_a_reserved_or_duplicate_name(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        ductjax.Controller(name="paired", label="", init=len, step=len, gains={})
    mod = _module(tmp_path)
    (tmp_path / f"{mod}_dup.py").write_text(
        f"from {mod} import CLONE\nimport dataclasses\n"
        "BS = dataclasses.replace(CLONE, name='backstepping')\n"
    )
    with pytest.raises(StudyError, match="duplicate controller names"):
        load_study(_study(tmp_path, ["backstepping", f"{mod}_dup:BS"]))


@pytest.mark.parametrize(
    "controllers",
    [
        ["backstepping_ipd"],
        ["backstepping_ipd", "backstepping"],
        ["backstepping", "backstepping_ipd", "{mod}:CLONE"],
    ],
)
def test_one_two_or_three_controllers_run_summarise_and_report(tmp_path, controllers):
    mod = _module(tmp_path)
    controllers = [c.format(mod=mod) for c in controllers]
    cfg = load_study(_study(tmp_path, controllers))
    r = ductjax.open_results(run_study(cfg, progress=False))
    names = cfg.controller_names
    assert r.controllers == names and r.attrs["schema"] == "ductjax-study/2"
    assert set(r.paired) == set(names[1:])
    base = r.metrics[names[0]]
    for c in names[1:]:
        d = base["pos_rms"] - r.metrics[c]["pos_rms"]  # every sample finishes ok here
        assert r.paired[c]["pos_rms"]["mean"] == pytest.approx(d.mean(), rel=1e-12)
        assert r.paired[c]["pos_rms"]["win_rate"] == np.mean(d > 0)
    text = format_summary(r)
    assert text.count("paired: ") == len(names) - 1
    for c in names[1:]:
        assert f"paired: {names[0]} − {c}" in text
    page = write_report(r, tmp_path / "report")
    html = page.read_text()
    figures = {p.stem for p in (tmp_path / "report").glob("*.png")}
    if len(names) == 2:
        assert "mc_paired_difference" in figures
    for c in names[1:] if len(names) > 2 else ():
        assert f"mc_paired_difference_{c}" in figures
    assert html.count("<h2>Paired comparison") == len(names) - 1
    from ductjax.figures.plots import CONTROLLER_COLORS, OKABE_ITO, color_of

    # each controller's colour follows its name (the built-ins' are fixed), none alike
    colors = [color_of(c) for c in names]
    assert all(color_of(c) == CONTROLLER_COLORS[c] for c in names if c in CONTROLLER_COLORS)
    assert len(set(colors)) == len(colors) and set(colors) <= set(OKABE_ITO)


def test_a_file_opens_where_its_controller_module_is_gone(tmp_path):
    mod = _module(tmp_path)
    out = run_study(
        load_study(_study(tmp_path, ["backstepping", f"{mod}:CLONE"], n=8)), progress=False
    )
    (tmp_path / f"{mod}.py").unlink()
    sys.modules.pop(mod, None)
    r = ductjax.open_results(out)  # the stored config is not imported to read the metrics
    assert r.controllers == ("backstepping", "my_bs") and r.labels["my_bs"] == "my clone"
    assert r.metrics["my_bs"]["pos_rms"].shape == (8,)
    assert "paired: backstepping − my_bs" in format_summary(r)
    with pytest.raises(StudyError, match=f"no module '{mod}'"):
        r.config.controllers()


def test_a_schema_1_file_still_opens():
    # results/paper_nominal_mc/paper_nominal_mc.h5 as version 0.1 wrote it (schema 1), less
    # its /traces to keep the file small
    path = ROOT / "tests" / "data" / "schema1_paper_nominal_mc.h5"
    with h5py.File(path, "r") as f:
        assert f.attrs["schema"] == "ductjax-study/1"
        raw = {m: dict(f[f"summary/paired/{m}"].attrs) for m in f["summary/paired"]}
    r = ductjax.open_results(path)
    assert r.controllers == ("backstepping", "backstepping_ipd")
    assert list(r.paired) == ["backstepping_ipd"]  # /1 was backstepping − backstepping_ipd
    assert r.paired["backstepping_ipd"] == {
        m: {k: (v.item() if hasattr(v, "item") else v) for k, v in a.items()}
        for m, a in raw.items()
    }
    assert "paired: backstepping − backstepping_ipd" in format_summary(r)


def test_paired_win_rate_counts_ties_as_no_win():
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    b = np.array([1.0, 1.0, 3.0, 5.0, 4.0])  # d = a - b = 0, 1, 0, -1, 1
    ok = np.array([True, True, True, True, False])
    p = stats.paired_difference(a, b, ok, rng=np.random.default_rng(0))
    assert p["n_ok"] == 4 and p["win_rate"] == 0.25 and p["mean"] == 0.0


def test_every_controller_is_compared_with_the_first_on_the_old_streams():
    cfg = load_study({"study": {"controllers": ["backstepping", "backstepping_ipd"], "seed": 5}})
    rng = np.random.default_rng(1)
    metrics = {c: {m: rng.normal(size=20) for m in SUMMARY_METRICS} for c in cfg.controller_names}
    for c in metrics:
        metrics[c]["status"] = np.zeros(20, np.int8)
    metrics["backstepping"]["status"][3] = 2  # a diverged baseline sample is not paired
    metrics["backstepping_ipd"]["pos_rms"] = metrics["backstepping"]["pos_rms"].copy()
    metrics["backstepping_ipd"]["pos_rms"][:5] -= 1.0  # samples 0..4 are wins, except 3
    _, paired = summarize_metrics(cfg, metrics)
    assert list(paired) == ["backstepping_ipd"]
    p = paired["backstepping_ipd"]["pos_rms"]
    assert p["n_ok"] == 19 and p["win_rate"] == 4 / 19  # 15 ties are not wins
    mi = SUMMARY_METRICS.index("pos_rms")
    ok = np.arange(20) != 3
    want = stats.paired_difference(
        metrics["backstepping"]["pos_rms"],
        metrics["backstepping_ipd"]["pos_rms"],
        ok,
        rng=np.random.default_rng([5, 99, mi]),
    )
    assert p == want


def test_every_summary_cell_is_its_own_stream_whatever_the_threads(monkeypatch):
    """/summary and /summary/paired are computed side by side in threads: each cell must
    still be the statistic of its own metric on its own stream, [seed, controller index,
    metric index] (paired: [seed, 99, metric index]), in one thread or two."""
    from ductjax.analysis import study

    names = ["backstepping", "backstepping_ipd"]
    cfg = load_study({"study": {"controllers": names, "seed": 7}})
    rng = np.random.default_rng(3)
    metrics = {c: {m: rng.normal(size=50) for m in SUMMARY_METRICS} for c in names}
    for c in names:
        metrics[c]["status"] = np.zeros(50, np.int8)
    metrics["backstepping_ipd"]["status"][:4] = 2
    got = {}
    for cores in (1, 2):
        monkeypatch.setattr(study, "usable_cores", lambda cores=cores: cores)
        got[cores] = summarize_metrics(cfg, metrics)
    assert got[1] == got[2]
    summary, paired = got[2]
    for ci, c in enumerate(names):
        ok = metrics[c]["status"] == 0
        for mi, m in enumerate(SUMMARY_METRICS):
            want = stats.summarize(metrics[c][m], ok, np.random.default_rng([7, ci, mi]))
            assert summary[c][m] == want, (c, m)
    assert list(paired) == names[1:]
    ok = metrics["backstepping_ipd"]["status"] == 0
    for mi, m in enumerate(SUMMARY_METRICS):
        want = stats.paired_difference(
            metrics["backstepping"][m],
            metrics["backstepping_ipd"][m],
            ok,
            rng=np.random.default_rng([7, 99, mi]),
        )
        assert paired["backstepping_ipd"][m] == want, m
