"""Commands that must not destroy or mix work (docs/results-format.md, "Who writes a group"):
``run --overwrite`` keeps the analysis groups whose inputs are bitwise unchanged and names
those it drops; a group that comes out as the file holds it leaves the file's bytes, and a
rewrite leaves the file no larger than a fresh copy; every analysis command writes through
one writer that holds the study's lock while it computes, and merges per controller."""

import hashlib
import importlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from ductjax import store
from ductjax.analysis.study import study_draws
from ductjax.commands import main

ROOT = Path(__file__).resolve().parents[1]
# The shapes of tests/test_reliability_store.py's study (one compiled program for both).
STUDY = (
    '[study]\nname = "tiny"\nn_samples = 16\nchunk_size = 8\n[time]\nhorizon = 2.0\n'
    "[requirements]\npos_max = 0.05\n"
)


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny study (16 samples, 2 s, with /requirements) and its study file."""
    d = tmp_path_factory.mktemp("finished")
    study = d / "tiny.toml"
    study.write_text(STUDY)
    out = d / "tiny.h5"
    assert main(["run", str(study), "--out", str(out), "--no-report"]) == 0
    return study, out


@pytest.fixture
def copy(finished, tmp_path):
    """(study file, a fresh copy of the finished file, a study file of another seed)."""
    study, src = finished
    out = tmp_path / "tiny.h5"
    shutil.copyfile(src, out)
    other = tmp_path / "seed7.toml"
    other.write_text(STUDY.replace('name = "tiny"\n', 'name = "tiny"\nseed = 7\n'))
    return study, out, other


def _objects(path: Path, groups) -> dict:
    """Every object under ``groups`` of ``path`` ("/": the root alone): its attributes (stored type and value) and,
    for a dataset, its dtype, shape and bytes."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            attrs = {
                k: (str(obj.attrs.get_id(k).dtype), repr(np.asarray(obj.attrs[k]).tolist()))
                for k in obj.attrs
            }
            data = None
            if isinstance(obj, h5py.Dataset):
                v = obj[()]
                raw = repr(v.tolist()) if v.dtype.kind == "O" else v.tobytes()
                data = (str(v.dtype), v.shape, raw)
            out[name] = (attrs, data)

        for g in groups:
            visit(g, f[g])
            if g != "/":  # "/": the root attributes alone
                f[g].visititems(lambda n, o, g=g: visit(f"{g}/{n}", o))
    return out


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------------
# run --overwrite


def test_overwrite_keeps_analysis_groups_whose_inputs_are_unchanged(copy, capsys):
    study, out, other = copy
    store.write_group(
        out, "gsa", {"attrs": {"metric": "pos_rms"}, "backstepping": {"ST": np.array([0.5, 0.25])}}
    )
    store.write_group(out, "notes", {"attrs": {"by": "hand"}, "x": np.arange(3)})
    before = _objects(out, ("gsa", "notes", "samples", "metrics"))
    capsys.readouterr()
    assert main(["run", str(study), "--out", str(out), "--no-report", "--overwrite"]) == 0
    assert "dropped" not in capsys.readouterr().err
    # carried over bit for bit, and the study rebuilt the same samples and metrics
    assert _objects(out, ("gsa", "notes", "samples", "metrics")) == before

    # another seed: other samples, so the groups computed on the old ones go, and it is said
    assert main(["run", str(other), "--out", str(out), "--no-report", "--overwrite"]) == 0
    said = [ln for ln in capsys.readouterr().err.splitlines() if "dropped" in ln]
    assert len(said) == 1 and said[0].startswith("ductjax: warning: "), said
    assert "/gsa" in said[0] and "/notes" in said[0] and "`ductjax gsa`" in said[0]
    with h5py.File(out, "r") as f:
        assert "gsa" not in f and "notes" not in f and "requirements" in f
        assert f.attrs["seed"] == 7


def test_overwrite_with_other_metrics_drops_the_groups_in_the_library_too(copy):
    _, out, other = copy
    store.write_group(out, "worst_case", {"backstepping": {"attrs": {"value": 1.0}}})
    from ductjax import load_study, run_study

    with pytest.warns(UserWarning, match=r"dropped /worst_case.*`ductjax worst-case`"):
        run_study(load_study(other), out, overwrite=True, progress=False)
    assert "worst_case" not in store.open_results(out).extra


# ----------------------------------------------------------------------------------------
# Rewrites: nothing when nothing changes, never larger than a fresh copy


def test_verify_with_current_verdicts_leaves_the_file_byte_for_byte(copy, capsys):
    study, out, _ = copy
    before = _md5(out)
    for _ in range(2):
        assert main(["verify", str(study), str(out)]) == 0
    assert capsys.readouterr().out.count("/requirements is current; the file is left as") == 2
    assert _md5(out) == before


def test_a_rewrite_leaves_the_file_no_larger_than_a_fresh_write(finished, copy, tmp_path):
    study, out, _ = copy
    fresh = finished[1]  # the file as `run` wrote it, fresh
    stricter = tmp_path / "stricter.toml"
    stricter.write_text(STUDY.replace("pos_max = 0.05", "pos_max = 0.04"))
    everything = ("samples", "metrics", "errors", "nominal", "traces", "summary", "requirements")
    sizes = []
    for s in (stricter, study, stricter, study):  # each rewrites /requirements
        before = _md5(out)
        assert main(["verify", str(s), str(out)]) == 0
        assert _md5(out) != before
        sizes.append(out.stat().st_size)
    # back to the study's own limits: the content of the fresh file, and no larger than it
    assert _objects(out, ("/", *everything)) == _objects(fresh, ("/", *everything))
    assert sizes[1] <= fresh.stat().st_size
    assert sizes[2:] == sizes[:2]  # the same content, the same size: nothing accumulates


# ----------------------------------------------------------------------------------------
# One writer: the lock held while computing, one merge policy


@pytest.mark.parametrize(
    "cmd, module, fn, extra",
    [
        ("worst-case", "ductjax.analysis.worstcase", "run_worst_case", []),
        ("margin", "ductjax.analysis.margin", "run_margins", []),
        ("rare", "ductjax.analysis.rare", "run_rare", []),
        ("verify", "ductjax.engine.verdicts", "verdict_groups", []),
        ("sensitivity", "ductjax.analysis.sensitivity", "compile_ahead", []),
        ("tune", "ductjax.analysis.tuning", "tune", []),
        ("gsa", "ductjax.analysis.gsa", "run_gsa", ["--n-base", "2"]),
    ],
)
def test_every_analysis_command_computes_under_the_writer_lock(
    copy, monkeypatch, cmd, module, fn, extra
):
    study, out, _ = copy
    before = _md5(out)
    lock = Path(f"{out}.lock")
    seen = []

    class Computed(Exception):
        pass

    def compute(*args, **kw):  # the command's computation: who holds the lock now?
        seen.append(lock.read_text().strip() if lock.exists() else None)
        raise Computed

    monkeypatch.setattr(importlib.import_module(module), fn, compute)
    with pytest.raises(Computed):
        main([cmd, str(study), "--out", str(out), "-q", *extra])
    assert seen == [str(os.getpid())]
    assert not lock.exists() and _md5(out) == before


# verify, held in its computation until a line comes on stdin
_HELD_VERIFY = """
import sys
from ductjax.engine import verdicts
from ductjax.commands import main
real = verdicts.verdict_groups
def held(*args, **kw):
    print("computing", flush=True)
    sys.stdin.readline()
    return real(*args, **kw)
verdicts.verdict_groups = held
sys.exit(main(["verify", sys.argv[1], sys.argv[2], "-q"]))
"""


def test_no_analysis_group_lands_in_another_studys_file(copy, tmp_path, capsys):
    study, out, other = copy
    stricter = tmp_path / "stricter.toml"  # so that verify writes its group
    stricter.write_text(STUDY.replace("pos_max = 0.05", "pos_max = 0.04"))
    samples = _objects(out, ("samples", "metrics"))
    child = subprocess.Popen(
        [sys.executable, "-c", _HELD_VERIFY, str(stricter), str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        assert child.stdout.readline().strip() == "computing"
        # another study's run on the same file while the analysis computes: refused at once
        assert main(["run", str(other), "--out", str(out), "--no-report", "--overwrite"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("ductjax: error: ") and "\n" not in err
        assert f"in use by process {child.pid}" in err
        child.stdin.write("go\n")
        child.stdin.flush()
        assert child.wait(timeout=300) == 0, child.stderr.read()
    finally:
        child.kill()
        child.wait()
    with h5py.File(out, "r") as f:
        assert f.attrs["seed"] == 0
        assert f["requirements/backstepping/pos_max"].attrs["limit"] == 0.04
    assert _objects(out, ("samples", "metrics")) == samples


def test_the_writer_merges_with_the_group_as_it_is_at_the_write(copy):
    study, out, _ = copy
    from ductjax import load_study

    config = load_study(study)
    store.write_group(out, "rare", {"attrs": {"controllers": ["backstepping"], "p0": 0.1}})
    with store.analysis(config, out, str(study), group="rare") as job:
        journal = job.journal({"n_per_level": 20})
        journal.save("level_0", {"x": np.arange(2)})
        assert journal.dir.is_dir()
        # meanwhile (this process holds the lock: it is re-entrant) another controller's
        # subgroup is written: the merge starts from the file as it is now, not at start-up
        with store.analysis(config, out, str(study), group="rare") as inner:
            inner.write({"backstepping": {"attrs": {"p_fail": 0.5}}})
        tree = job.write(
            {"backstepping_ipd": {"attrs": {"p_fail": 0.25}}},
            attrs={"controllers": ["backstepping_ipd"], "p0": 0.2},
        )
        assert not journal.dir.exists()
    r = store.open_results(out).extra["rare"]
    assert r["backstepping"]["attrs"]["p_fail"] == 0.5
    assert r["backstepping_ipd"]["attrs"]["p_fail"] == 0.25
    # the attributes are the last writer's, `controllers` those the group holds, study order
    assert r["attrs"]["p0"] == 0.2
    assert list(r["attrs"]["controllers"]) == ["backstepping", "backstepping_ipd"]
    assert list(tree["attrs"]["controllers"]) == list(r["attrs"]["controllers"])


def test_the_fingerprint_is_checked_again_at_the_write(copy, tmp_path, monkeypatch, capsys):
    """A file replaced by another study's while the command computes (by hand: every ductjax
    writer waits for the lock) gets no group: one line, exit 2, its bytes as they were."""
    study, out, other = copy
    from ductjax import load_study
    from ductjax.analysis import gsa

    foreign = store.ensure_study_file(load_study(other), tmp_path / "seed7.h5", study_draws)

    def computing(*args, **kw):  # the file is swapped in the middle of the computation
        shutil.copyfile(foreign, out)
        return {}

    monkeypatch.setattr(gsa, "run_gsa", computing)
    capsys.readouterr()
    assert main(["gsa", str(study), "--out", str(out), "-q", "--n-base", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ductjax: error: ") and err.count("\n") == 1
    assert "different study" in err
    assert _md5(out) == _md5(foreign)


def test_overwrite_replaces_another_studys_file_and_only_then(copy, tmp_path, monkeypatch, capsys):
    """An analysis command's --out at a results file of another study: refused with one line
    and the file's bytes as they were; with --overwrite, replaced by a file of this study (its
    root attributes and the study's own draws in /samples) before the group is added."""
    study, out, other = copy
    from ductjax import load_study
    from ductjax.analysis import gsa

    foreign = tmp_path / "foreign.h5"
    shutil.copyfile(out, foreign)  # the seed-0 study's file, at the seed-7 study's --out
    before = _md5(foreign)
    from ductjax.commands import gsa as gsa_command

    monkeypatch.setattr(gsa, "run_gsa", lambda *a, **kw: {"backstepping": {"S1": np.ones(2)}})
    monkeypatch.setattr(gsa_command, "format_gsa", lambda results: "")
    argv = ["gsa", str(other), "--out", str(foreign), "-q", "--n-base", "2"]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "different study" in err and "--overwrite" in err
    assert _md5(foreign) == before
    assert main([*argv, "--overwrite"]) == 0
    seven = load_study(other)
    with h5py.File(foreign, "r") as f:
        assert f.attrs["seed"] == 7 and "metrics" not in f and "gsa" in f
        for k, v in study_draws(seven).items():
            assert f[f"samples/{k}"][()].tobytes() == np.asarray(v).tobytes(), k
    # a second run of the same study merges into its own file: --overwrite replaces nothing
    samples = _objects(foreign, ("samples",))
    assert main([*argv, "--overwrite"]) == 0
    assert _objects(foreign, ("samples",)) == samples


RARE = """
[study]
name = "rare2"
n_samples = 4
controllers = ["backstepping", "backstepping_ipd"]
trace_samples = 0
store_errors = false
[time]
horizon = 0.5
[requirements]
pos_max = 0.02
[rare]
n_per_level = 20
max_levels = 2
"""


def test_two_controller_runs_of_rare_keep_both(tmp_path):
    study = tmp_path / "rare2.toml"
    study.write_text(RARE)
    out = tmp_path / "rare2.h5"
    a = ["rare", str(study), "--out", str(out), "-q"]
    assert main([*a, "--controller", "backstepping_ipd"]) == 0
    first = _objects(out, ("rare/backstepping_ipd",))
    assert main([*a, "--controller", "backstepping"]) == 0
    with h5py.File(out, "r") as f:
        assert sorted(f["rare"]) == ["backstepping", "backstepping_ipd"]
        assert list(f["rare"].attrs["controllers"]) == ["backstepping", "backstepping_ipd"]
    assert _objects(out, ("rare/backstepping_ipd",)) == first  # kept bit for bit


# ----------------------------------------------------------------------------------------
# Each analysis command: its arguments and one call into the writer


ANALYSIS_COMMANDS = ("sensitivity", "tune", "gsa", "worst_case", "margin", "rare", "verify")


@pytest.mark.parametrize("name", ANALYSIS_COMMANDS)
def test_each_analysis_commands_main_is_at_most_25_lines(name):
    import ast

    tree = ast.parse((ROOT / "ductjax" / "commands" / f"{name}.py").read_text())
    (fn,) = [f for f in tree.body if isinstance(f, ast.FunctionDef) and f.name == "main"]
    assert fn.end_lineno - fn.lineno + 1 <= 25


# A study of tests/test_sensitivity.py's shapes (2 samples, 0.2 s, one FD sample).
SMALL = '[study]\nname = "s"\nn_samples = 2\n[time]\nhorizon = 0.2\n[sensitivity]\nfd_samples = 1\n'


def _stand_in_sensitivity(config, controller, progress=None):
    """A gain sensitivity of ones (no gradient programs to compile): the merge of its group
    is what the test is about."""
    from ductjax.analysis.sensitivity import GainSensitivity

    names = config.controller(controller).gain_names
    one, n = np.ones(len(names)), config.study.n_samples
    grads = {u.name: np.ones(n) for u in config.uncertainty}
    return GainSensitivity(
        controller,
        "pos_rms",
        names,
        1.0,
        n,
        n,
        one,
        one,
        one,
        1,
        1e-6,
        one,
        one,
        0 * one,
        grads,
        0.0,
    )


@pytest.mark.parametrize("cmd, extra", [("sensitivity", []), ("gsa", ["--n-base", "2"])])
def test_sensitivity_and_gsa_keep_the_members_they_do_not_compute(
    tmp_path, monkeypatch, cmd, extra
):
    """The one merge policy for the commands that compute every controller at once: a member
    of the group they do not write (here one written by hand) is kept bit for bit."""
    from ductjax import load_study
    from ductjax.analysis import sensitivity as S

    monkeypatch.setattr(S, "compile_ahead", lambda *a: None)
    monkeypatch.setattr(S, "gain_sensitivity", _stand_in_sensitivity)
    study = tmp_path / "s.toml"
    study.write_text(SMALL)
    out = tmp_path / "s.h5"
    store.ensure_study_file(load_study(study), out, study_draws)
    store.write_group(out, cmd, {"by_hand": {"attrs": {"note": "kept"}, "x": np.arange(3.0)}})
    kept = _objects(out, (f"{cmd}/by_hand",))
    assert main([cmd, str(study), "--out", str(out), "-q", *extra]) == 0
    with h5py.File(out, "r") as f:
        assert sorted(f[cmd]) == ["backstepping", "backstepping_ipd", "by_hand"]
        assert f[cmd]["backstepping"].attrs["n_samples" if cmd == "sensitivity" else "n_base"] == 2
    assert _objects(out, (f"{cmd}/by_hand",)) == kept


WC2 = """
[study]
name = "wc2"
n_samples = 4
controllers = ["backstepping", "backstepping_ipd"]
[time]
horizon = 0.5
[uncertainty]
mu_y = { uniform = [0.3, 0.7] }
[worst_case]
n_starts = 2
steps = 1
n_disturbances = 2
"""

#: The box coordinate of each controller's worst plant in the searches stood in below.
_WORST_U = {"backstepping": 0.25, "backstepping_ipd": 1.0}


def _stand_in_search(config, controller, metric, mc_u, box=None, progress=None, *, journal=None):
    """A worst-case search that "finds" the plant at ``_WORST_U`` (no gradient programs to
    compile): the cross table is what this test is about."""
    from ductjax.analysis import worstcase as W

    box = box or W.support_box(config)
    x = box.to_x(np.full(len(box.names), _WORST_U[controller]))
    value = float(W.forward_values(config, controller, box, x=x[None], metric=metric)[0])
    z = np.zeros((1, 1))
    return W.WorstCase(controller, metric, box, x, value, z, z[0], z[0], 2, 1.0, 0.0)


def test_worst_case_runs_of_one_controller_each_make_the_whole_cross_table(tmp_path, monkeypatch):
    """``worst-case --controller A`` then ``--controller B`` leave the cross table a run of
    both makes (each controller at each one's worst plant), not A's row without B's column:
    each entry the max over the shared disturbance draws at that plant, from the forward
    engine directly."""

    from ductjax import load_study
    from ductjax.analysis import worstcase as W
    from ductjax.engine import montecarlo as mc

    monkeypatch.setattr(W, "worst_case", _stand_in_search)
    study = tmp_path / "wc2.toml"
    study.write_text(WC2)
    one, both = tmp_path / "one.h5", tmp_path / "both.h5"
    for c in ("backstepping_ipd", "backstepping"):
        assert main(["worst-case", str(study), "--out", str(one), "-q", "--controller", c]) == 0
    assert main(["worst-case", str(study), "--out", str(both), "-q"]) == 0

    config = load_study(study)
    box, keys = W.support_box(config), W.disturbance_keys(config)
    ctrls = config.controller_names
    tables = []
    for path in (one, both):
        with h5py.File(path, "r") as f:
            g = f["worst_case"]
            assert sorted(g) == sorted(ctrls)
            tables.append({c: dict(g[c]["cross"].attrs) for c in ctrls})
            plants = {w: g[w]["params"].attrs["mu_y"] for w in ctrls}
    assert tables[0] == tables[1]
    for c in ctrls:
        assert sorted(tables[0][c]) == sorted(ctrls)
        for w in ctrls:
            draws = {"mu_y": np.full(len(keys), plants[w])}
            m, _ = mc.evaluate(config, c, draws, disturbance_keys=keys)
            want = float(np.max(np.asarray(m.pos_max)))
            assert tables[0][c][w] == pytest.approx(want, rel=1e-12)
    assert plants["backstepping"] == pytest.approx(box.to_x(np.array([0.25]))[0])
