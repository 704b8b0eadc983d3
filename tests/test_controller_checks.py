"""A user's controller is checked once, abstractly, when its study loads: a wrong torque
shape, return arity or cstate, a step that raises or a module that exits on import is one
error line, exit status 2, and nothing written (docs/model.md, "Controllers")."""

from __future__ import annotations

import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from ductjax.commands import main as cli_main
from ductjax.engine import montecarlo as mc
from ductjax.model import controllers as C
from ductjax.model.config import StudyError, load_study
from ductjax.model.params import cast
from ductjax.model.rollout import rollout

_ids = itertools.count()

# One module of steps, each wrong in one way (or right: ``weak``, whose init returns a Python
# number that lax.scan promotes to the step's float64).
STEPS = """
import jax.numpy as jnp
from ductjax import Controller, ControlInfo
from ductjax.model.controllers.backstepping import backstepping_input, computed_torque


def init(params):
    return ()


def law(obs, ref, params):
    u, info, _ = backstepping_input(obs, ref, params.gains)
    return computed_torque(params.model, obs, u), info


def three(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return jnp.concatenate([t, t[:1]]), c, info


def one(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t[:1], c, info


def column(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t[:, None], c, info


def square(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return jnp.stack([t, t], 1), c, info


def scalar(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t[0], c, info


def pair(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t, c


def raises(c, obs, ref, p):
    raise ValueError("no torque today")


def grows(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t, (obs.v,), info


def init_float(params):
    return jnp.zeros(2, jnp.float32)


def retypes(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t, c + obs.v, info


def no_info(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t, c, (info.vc1, info.vc2)


def init_weak(params):
    return 0.0


def weak(c, obs, ref, p):
    t, info = law(obs, ref, p)
    return t, c + obs.v, info


G = {"k1": 9.0, "k2": 40.0, "k3": 0.0, "k4": 20.0}


def make(name, step, init=init):
    return Controller(name=name, label=name, init=init, step=step, gains=G)


THREE, ONE, COLUMN, SQUARE = make("three", three), make("one", one), make("column", column), \\
    make("square", square)
SCALAR, PAIR, RAISES, GROWS = make("scalar", scalar), make("pair", pair), \\
    make("raises", raises), make("grows", grows)
RETYPES = make("retypes", retypes, init_float)
NO_INFO = make("no_info", no_info)
WEAK = make("weak", weak, init_weak)
"""


def _write_study(tmp_path: Path, name: str, controllers: str, **study: object) -> Path:
    """A 4-sample, 1-second study file in ``tmp_path`` with ``[study]`` keys ``study``."""
    keys = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in study.items())
    p = tmp_path / "study.toml"
    p.write_text(
        f"[study]\nname = {name!r}\nn_samples = 4\ncontrollers = [{controllers}]\n{keys}"
        f'out = "{tmp_path / "out" / name}.h5"\n[time]\nhorizon = 1.0\n'
    )
    return p


def _study(tmp_path: Path, entry: str, code: str = STEPS, dtype: str = "float64") -> Path:
    mod = f"checked_ctrl_{next(_ids)}"
    (tmp_path / f"{mod}.py").write_text(code)
    return _write_study(
        tmp_path, "checked", f'"backstepping", "{mod}:{entry}"', chunk_size=4, dtype=dtype
    )


@pytest.mark.parametrize(
    "attr, says",
    [
        ("THREE", "got a torque of shape (3,)"),
        ("ONE", "got a torque of shape (1,)"),
        ("COLUMN", "got a torque of shape (2, 1)"),
        ("SQUARE", "got a torque of shape (2, 2)"),
        ("SCALAR", "got a torque of shape ()"),
        ("PAIR", "got a tuple of 2 values"),
        ("RAISES", "step(cstate, obs, ref, params) raised ValueError: no torque today"),
        ("GROWS", "init gives PyTreeDef(()), step PyTreeDef((*,))"),
        ("RETYPES", "the cstate is float32[2] from init, float64[2] from step"),
        ("NO_INFO", "an info ControlInfo(vc1, vc2) of scalars; got a tuple of 2 values"),
    ],
)
@pytest.mark.parametrize("command", ["run", "simulate"])
def test_a_wrong_controller_is_one_line_before_anything_is_written(
    tmp_path, capsys, attr, says, command
):
    study = _study(tmp_path, attr)
    mod = next(tmp_path.glob("checked_ctrl_*.py")).stem
    assert cli_main([command, str(study)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"ductjax: error: [study] controllers: controller {mod}:{attr}: ")
    assert err.count("\n") == 1 and says in err, err
    if attr in ("THREE", "ONE", "COLUMN", "SQUARE", "SCALAR", "PAIR"):
        assert "step must return (torque of shape (2,), cstate, info)" in err
    assert not (tmp_path / "out").exists()  # no results file, no .partial/
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_the_builtins_and_a_weakly_typed_cstate_pass_the_check(tmp_path, dtype):
    cfg = load_study(_study(tmp_path, "WEAK", dtype=dtype))  # checked on load: no error
    for c in (*C.CONTROLLERS.values(), cfg.controller("weak")):
        C.check_signature(c, mc.controller_params(cfg, c))
    # the rule the check applies to a weak cstate is lax.scan's: the rollout traces
    c = cfg.controller("weak")
    t = mc.dtype_of(cfg)
    m, _ = jax.eval_shape(
        lambda: rollout(
            cast(cfg.plant, t),
            c,
            mc.controller_params(cfg, c),
            cast(cfg.reference, t),
            jax.random.key(0),
            mc.time_grid(cfg),
        )
    )
    assert m.pos_max.dtype == jnp.dtype(t)


@pytest.mark.parametrize(
    "code, says",
    [
        ("import sys\nsys.exit(3)\n", "it called sys.exit(3)"),
        ("raise RuntimeError('no\\nsecond line')\n", "RuntimeError: no"),
        ("def f(:\n", "SyntaxError: "),
    ],
)
def test_a_module_that_exits_or_raises_on_import_is_one_line(tmp_path, capsys, code, says):
    study = _study(tmp_path, "X", code=code)
    mod = next(tmp_path.glob("checked_ctrl_*.py")).stem
    with pytest.raises(StudyError, match=f"importing '{mod}' failed"):
        load_study(study)
    assert cli_main(["run", str(study), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ductjax: error: [study] controllers: ")
    assert err.count("\n") == 1 and says in err and mod in err, err
    assert not (tmp_path / "out").exists()


# A controller module that takes a constant from a helper module beside it.
USES_HELPER = """
from ductjax import Controller
from ductjax.model.controllers.backstepping import backstepping_input, computed_torque
from {helper} import SCALE

OFFSET = 1.0


def init(params):
    return ()


def step(cstate, obs, ref, params):
    u, info, _ = backstepping_input(obs, ref, params.gains)
    return SCALE * OFFSET * computed_torque(params.model, obs, u), cstate, info


CTRL = Controller(name="helped", label="helped", init=init, step=step,
                  gains={"k1": 9.0, "k2": 40.0, "k3": 0.0, "k4": 20.0})
"""


class _Stop(Exception):
    pass


def _stop_after_first(start, stop):
    raise _Stop


def _partial_study(tmp_path: Path) -> tuple[Path, Path, Path]:
    """(study, controller module, helper module) of a 4-sample study in chunks of 2, killed
    after its first chunk."""
    n = next(_ids)
    helper, ctrl = tmp_path / f"helper_{n}.py", tmp_path / f"helped_{n}.py"
    helper.write_text("SCALE = 1.0\n")
    ctrl.write_text(USES_HELPER.replace("{helper}", helper.stem))
    study = _write_study(tmp_path, "helped", f'"{ctrl.stem}:CTRL"', chunk_size=2, trace_samples=0)
    from ductjax.analysis.study import run_study

    with pytest.raises(_Stop):
        run_study(load_study(study), progress=False, on_chunk=_stop_after_first)
    assert (tmp_path / "out" / "helped.h5.partial" / "chunk_0000000000_0000000002.h5").exists()
    return study, ctrl, helper


def test_a_partial_study_resumes_only_with_the_same_controller_code(tmp_path, capsys):
    from ductjax import store
    from ductjax.analysis.study import run_study

    study, ctrl, helper = _partial_study(tmp_path)
    partial = tmp_path / "out" / "helped.h5.partial"
    before = sorted(p.name for p in partial.iterdir())
    for edited, original in [(ctrl, ctrl.read_text()), (helper, helper.read_text())]:
        edited.write_text(original.replace("1.0", "1.5"))  # a constant changed
        assert cli_main(["run", str(study), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"ductjax: error: {partial}: ")
        assert f"module {edited.stem} changed" in err and "--overwrite" in err
        assert sorted(p.name for p in partial.iterdir()) == before  # left as it was
        edited.write_text(original)
    # the same code again: it resumes from the first chunk
    seen = []
    out = run_study(load_study(study), progress=False, on_chunk=lambda a, b: seen.append((a, b)))
    assert seen == [(2, 4)] and store.open_results(out).metrics["helped"]["pos_rms"].shape == (4,)


def test_overwrite_discards_a_partial_study_of_other_controller_code(tmp_path):
    from ductjax.analysis.study import run_study

    study, ctrl, _ = _partial_study(tmp_path)
    ctrl.write_text(ctrl.read_text() + "\n# edited\n")
    seen = []
    run_study(
        load_study(study), progress=False, overwrite=True, on_chunk=lambda a, b: seen.append(a)
    )
    assert seen == [0, 2]  # every chunk ran again


def test_a_builtin_study_stamp_and_fingerprint_have_no_controller_code(tmp_path, short_study):
    from ductjax import store

    cfg = load_study(short_study())
    p = store.PartialStore(tmp_path / "x.h5")
    p.open(cfg)
    lines = (p.dir / "study.toml").read_text().splitlines()
    assert lines[0] == f"# fingerprint {cfg.fingerprint()}" and lines[1].startswith("[")
