"""The command line's surface: the same flag means the same on every command, errors print
their own command's usage and name the closest flag or command, ``--version``, ``info``,
``init``, ``--set``, and the commands that read or write a file of their own import neither
JAX nor matplotlib."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

import ductjax
from ductjax import commands
from ductjax.commands import _flags
from ductjax.model.config import DEFAULT_UNCERTAINTY, StudyError, load_study

ROOT = Path(__file__).resolve().parents[1]
PAPER_MC = "results/paper_mc/paper_mc.h5"


def _parser_of(command: str):
    parser = commands.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices[command]


def _flags_of(command: str) -> set[str]:
    return {s for a in _parser_of(command)._actions for s in a.option_strings}


def _argv(command: str, *rest: str) -> list[str]:
    """A valid command line of ``command`` (its positional arguments filled in)."""
    positional = {"init": ["s.toml"], "report": ["f.h5"], "info": ["f.h5"], "bench": []}
    return [command, *positional.get(command, ["s.toml"]), *rest]


# -- one meaning per flag --------------------------------------------------------------------


def test_the_tables_agree():
    assert list(_flags.HELP) == list(commands.COMMANDS) == list(_flags.ADD_ARGUMENTS)
    from ductjax.analysis import margin
    from ductjax.figures import report
    from ductjax.model import reference

    assert _flags.REPORT_FORMATS == report.FORMATS
    assert _flags.MARGIN_PARAMETERS == margin.N_PER_PARAMETER
    assert set(_flags.STUDY_TEMPLATES) <= set(reference.PATHS)


@pytest.mark.parametrize("command", list(commands.COMMANDS))
def test_every_command_takes_quiet(command):
    for q in ("-q", "--quiet"):
        assert commands.build_parser().parse_args(_argv(command, q)).quiet is True


#: the commands that take a study file, and those that write a results file named by --out
STUDY_COMMANDS = [c for c in commands.COMMANDS if c not in ("init", "report", "info", "bench")]
OUT_COMMANDS = [c for c in STUDY_COMMANDS if c != "verify"]


@pytest.mark.parametrize("command", OUT_COMMANDS)
def test_out_is_a_results_file_everywhere(command):
    out = next(a for a in _parser_of(command)._actions if "--out" in a.option_strings)
    assert out.metavar == "FILE.h5" and out.help != "==SUPPRESS=="
    args = commands.build_parser().parse_args(_argv(command, "--out", "x.h5"))
    assert args.out == Path("x.h5")


@pytest.mark.parametrize("command", STUDY_COMMANDS)
def test_every_study_command_takes_set(command):
    args = commands.build_parser().parse_args(
        _argv(command, "--set", "study.n_samples=4", "--set", "time.horizon=2")
    )
    assert args.set == ["study.n_samples=4", "time.horizon=2"]


def test_overwrite_and_force_where_a_file_is_replaced_or_a_size_judged():
    for c in ("init", "simulate", "run"):
        assert "--overwrite" in _flags_of(c), c
    for c in ("simulate", "run", "sensitivity", "tune", "gsa", "worst-case", "margin", "rare"):
        assert "--force" in _flags_of(c), c


def test_report_names_its_folder_report_dir_and_still_takes_out(capsys):
    parse = commands.build_parser().parse_args
    assert parse(["report", "f.h5", "--report-dir", "d"]).report_dir == Path("d")
    assert parse(["report", "f.h5"]).report_dir is None
    assert capsys.readouterr().err == ""
    assert parse(["report", "f.h5", "--out", "d"]).report_dir == Path("d")  # the old name
    err = capsys.readouterr().err
    assert err.startswith("ductjax: warning: ") and "--report-dir" in err and err.count("\n") == 1


def test_verify_takes_the_file_as_a_positional(capsys):
    parse = commands.build_parser().parse_args
    assert parse(["verify", "s.toml", "f.h5"]).out == Path("f.h5")
    assert parse(["verify", "s.toml"]).out is None
    assert capsys.readouterr().err == ""
    for argv in (["verify", "s.toml", "--out", "f.h5"], ["verify", "--out", "f.h5", "s.toml"]):
        assert parse(argv).out == Path("f.h5"), argv  # the old flag, either side
        assert "deprecated" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["worst-case", "margin", "rare"])
def test_controller_is_repeatable(command):
    args = commands.build_parser().parse_args(
        _argv(command, "--controller", "a", "--controller", "b")
    )
    assert args.controller == ["a", "b"]


def test_worst_case_and_margin_search_every_controller_given(short_study):
    from ductjax.commands.worst_case import check_args

    config = load_study(short_study())
    parse = commands.build_parser().parse_args
    for command in ("worst-case", "margin"):
        both = ["--controller", "backstepping_ipd", "--controller", "backstepping"]
        args = parse([command, "s.toml", *both, "--controller", "backstepping"])
        assert check_args(args, config) == ("backstepping_ipd", "backstepping")
        args = parse([command, "s.toml", "--controller", "backstepping", "--controller", "x"])
        with pytest.raises(StudyError, match="--controller: 'x'"):
            check_args(args, config)


# -- errors ----------------------------------------------------------------------------------


def _usage_error(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as e:
        commands.main(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("command", list(commands.COMMANDS))
def test_an_unknown_flag_prints_its_commands_usage(capsys, command):
    err = _usage_error(capsys, _argv(command, "--no-such-flag"))
    assert err.startswith(f"usage: ductjax {command} "), err
    assert f"ductjax {command}: error: unrecognized arguments: --no-such-flag" in err


def test_a_missing_argument_prints_its_commands_usage(capsys):
    err = _usage_error(capsys, ["simulate", "-q"])
    assert err.startswith("usage: ductjax simulate ") and "required: STUDY.toml" in err


@pytest.mark.parametrize(
    "argv, hint",
    [
        (["rnu", "s.toml"], "did you mean run?"),
        (["worstcase", "s.toml"], "did you mean worst-case?"),
        (["gsa", "s.toml", "--n-bse", "4"], "did you mean --n-base?"),
        (["run", "s.toml", "--no-reprot"], "did you mean --no-report?"),
        (["report", "f.h5", "--format", "pgn"], "did you mean png?"),
    ],
)
def test_did_you_mean_a_command_flag_or_choice(capsys, argv, hint):
    err = _usage_error(capsys, argv)
    assert hint in err.splitlines()[-1], err


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        commands.main(["--version"])
    assert e.value.code == 0
    import ductjax

    out = capsys.readouterr().out
    assert out == f"ductjax {ductjax.__version__}\n"
    assert ductjax.__version__ == importlib.metadata.version("ductjax")


# -- did you mean a study key; --set ------------------------------------------------------


@pytest.mark.parametrize(
    "table, words",
    [
        ({"study": {"n_sample": 3}}, ["[study] n_sample: unknown key", "did you mean n_samples?"]),
        ({"tiem": {"horizon": 3.0}}, ["[tiem]: unknown section", "did you mean time?"]),
        ({"reference": {"kind": "duct_rout"}}, ["did you mean duct_route?"]),
        ({"uncertainty": {"arm_lenght": {"uniform": [0, 1]}}}, ["did you mean arm_length?"]),
    ],
)
def test_a_misspelt_key_names_the_closest(table, words):
    with pytest.raises(StudyError) as e:
        load_study(table)
    for w in words:
        assert w in str(e.value)


def test_set_changes_the_parsed_file_before_validation(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[study]\nn_samples = 10\n[reference]\nkind = "paper_sine"\n')
    c = load_study(
        f,
        overrides=[
            "study.n_samples=7",
            "time.horizon=2.5",
            "reference.kind=line",  # a bare word is a string
            "uncertainty.mu_y={ uniform = [0.4, 0.6] }",
            "study.controllers=['backstepping']",
        ],
    )
    assert (c.study.n_samples, c.time.horizon, c.reference_kind) == (7, 2.5, "line")
    assert c.controller_names == ("backstepping",)
    assert [u.name for u in c.uncertainty] == ["mu_y"]
    assert load_study(f).study.n_samples == 10  # the file is left as it is


@pytest.mark.parametrize(
    "item, words",
    [
        ("study.n_sample=3", ["--set study.n_sample=3:", "did you mean n_samples?"]),
        ("study.n_samples=-1", ["--set study.n_samples=-1:", "n_samples"]),
        ("studi.n_samples=3", ["--set studi.n_samples=3:", "did you mean study?"]),
        ("n_samples=3", ["--set n_samples=3: expected SECTION.KEY=VALUE"]),
        ("study.n_samples", ["--set study.n_samples: expected SECTION.KEY=VALUE"]),
        ("study.name.x=1", ["--set study.name.x=1: study.name is a value"]),
    ],
)
def test_a_bad_set_is_one_line_naming_it(tmp_path, capsys, item, words):
    f = tmp_path / "s.toml"
    f.write_text('[study]\nname = "s"\nn_samples = 4\n[requirements]\npos_max = 0.05\n')
    code = commands.main(["verify", str(f), "--set", item])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ductjax: error: "), err
    for w in words:
        assert w in lines[0], (w, err)
    assert not (tmp_path / "results").exists()


@pytest.mark.slow
def test_set_is_recorded_in_the_results_config(tmp_path, short_study, capsys):
    """The resolved study the file stores is the one --set made."""
    f = tmp_path / "s.toml"
    f.write_text('[study]\nname = "s"\nn_samples = 3\ntrace_samples = 1\n[time]\nhorizon = 5.0\n')
    out = tmp_path / "s.h5"
    argv = ["simulate", str(f), "--out", str(out), "--set", "time.horizon=1.5", "-q"]
    assert commands.main(argv) == 0, capsys.readouterr().err
    with h5py.File(out) as h:
        stored = tomllib.loads(h.attrs["config"])
    assert stored["time"]["horizon"] == 1.5
    assert load_study(f).time.horizon == 5.0


# -- info --------------------------------------------------------------------------------------


def test_info_says_what_the_file_holds(committed, capsys):
    path = committed(PAPER_MC)
    assert commands.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    with h5py.File(path) as f:
        n, ctrls = int(f.attrs["n_samples"]), [str(c) for c in f.attrs["controllers"]]
        assert f"study paper_mc, schema {f.attrs['schema']}" in out
        for g in f:
            assert f"/{g}" in out, g
        for c in ctrls:
            s = f[f"metrics/{c}/status"][()]
            assert f"/metrics/{c}: {n} samples, {int((s == 0).sum())} ok" in out
            a = f[f"requirements/{c}/pos_max"].attrs
            assert f"{a['p_fail']:.4f} [{a['p_fail_lo']:.4f}, {a['p_fail_hi']:.4f}]" in out
        assert f"created {f.attrs['created']}" in out
        assert f"jax_version {f.attrs['jax_version']}" in out


def test_info_prints_the_verdict_table_that_run_and_verify_print(committed, capsys):
    """One writer of the verdict table (ductjax.base.verdict_table), read here from the
    file by h5py alone and there from the store's reader."""
    from ductjax.engine.verdicts import format_verdicts

    for rel in (PAPER_MC, "results/duct_requirements/duct_requirements.h5"):
        path = committed(rel)
        assert commands.main(["info", str(path)]) == 0
        out = capsys.readouterr().out
        table = format_verdicts(ductjax.open_results(path).requirements)
        assert table and "\n".join("  " + x for x in table.splitlines()) in out


def test_info_names_a_formula_requirement_by_its_formula(committed, capsys):
    """A formula requirement has no limit (NaN in the file): info shows its formula."""
    path = committed("results/duct_requirements/duct_requirements.h5")
    assert commands.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    with h5py.File(path) as f:
        for r in f["requirements/backstepping"]:
            formula = f[f"requirements/backstepping/{r}"].attrs.get("formula")
            if formula:
                assert f"{r}: {formula}" in out, r
    assert "<= nan" not in out


def test_info_of_a_bad_file_is_one_line(tmp_path, capsys):
    (tmp_path / "x.h5").write_text("not hdf5")
    with h5py.File(tmp_path / "plain.h5", "w") as f:
        f["a"] = np.arange(3)
    for name, words in [
        ("missing.h5", "no such results file"),
        ("x.h5", "not an HDF5 file"),
        ("plain.h5", "not a ductjax results file"),
    ]:
        assert commands.main(["info", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("ductjax: error: ") and words in err


# -- init --------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", _flags.STUDY_TEMPLATES)
def test_init_writes_a_study_that_validates(tmp_path, capsys, path):
    f = tmp_path / "my_study.toml"
    assert commands.main(["init", "--path", path, str(f)]) == 0
    assert capsys.readouterr().out == f"wrote {f}\n"
    text = f.read_text()
    assert text.count("#") > 20  # commented
    c = load_study(f)
    assert (c.study.name, c.reference_kind) == ("my_study", path)
    assert c.uncertainty == DEFAULT_UNCERTAINTY
    assert c.requirements.limits
    # refused without --overwrite, replaced with it
    f.write_text("# mine\n")
    assert commands.main(["init", "--path", path, str(f)]) == 2
    assert "--overwrite" in capsys.readouterr().err and f.read_text() == "# mine\n"
    assert commands.main(["init", "--path", path, str(f), "--overwrite"]) == 0
    assert f.read_text() == text


# -- lazy imports ------------------------------------------------------------------------------

_PROBE = """
import sys
from ductjax.commands import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:
    code = e.code
heavy = sorted(m for m in ("jax", "jaxlib", "matplotlib", "scipy") if m in sys.modules)
print("HEAVY", ",".join(heavy), "CODE", code)
"""


def _probe(*argv: str) -> str:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    r = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv],
        env=env | {"PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    return r.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize(
    "argv",
    [["--help"], ["--version"], *([c, "--help"] for c in commands.COMMANDS)],
)
def test_help_imports_no_jax_nor_matplotlib(argv):
    assert _probe(*argv) == "HEAVY  CODE 0"


def test_info_and_init_import_no_jax_nor_matplotlib(committed, tmp_path):
    assert _probe("info", str(committed(PAPER_MC))) == "HEAVY  CODE 0"
    assert _probe("init", str(tmp_path / "s.toml")) == "HEAVY  CODE 0"


def test_verify_imports_no_jax_nor_matplotlib(committed, tmp_path):
    """verify reads the metrics (and, for formulas, the stored robustness) and computes the
    verdicts with NumPy and scipy alone; the file is left as it was (its verdicts are current)."""
    for study, rel in (
        ("studies/paper_mc.toml", PAPER_MC),
        ("studies/duct_requirements.toml", "results/duct_requirements/duct_requirements.h5"),
    ):
        copy = tmp_path / Path(rel).name
        copy.write_bytes(committed(rel).read_bytes())
        assert _probe("verify", str(ROOT / study), str(copy), "-q") == "HEAVY scipy CODE 0"
        assert copy.read_bytes() == committed(rel).read_bytes()


_EXTERNAL_VERIFY = """
import sys
from ductjax.commands import main
code = main(["verify", sys.argv[1], sys.argv[2], "-q", "--set", "requirements.pos_max=0.05"])
import jax
print("CODE", code, "X64", jax.config.jax_enable_x64, "CACHE", jax.config.jax_compilation_cache_dir)
"""


def test_verify_sets_up_jax_when_a_users_controller_imports_it(tmp_path):
    """A "module:attribute" controller is checked by tracing it, which imports JAX: the
    command's JAX setup (float64, the compilation cache) runs right after that import."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            _EXTERNAL_VERIFY,
            str(ROOT / "studies/three_controllers.toml"),
            str(tmp_path / "absent.h5"),
        ],
        env=env | {"PYTHONPATH": str(ROOT), "DUCTJAX_CACHE_DIR": str(tmp_path / "cache")},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "absent.h5" in r.stderr  # the one-line error of a missing file: exit status 2
    assert r.stdout.split()[-6:] == ["CODE", "2", "X64", "True", "CACHE", str(tmp_path / "cache")]


def test_tab_completion_with_argcomplete(tmp_path):
    """With the completion extra, the shell's tab completes commands and a command's flags
    (argcomplete's protocol: the line in COMP_LINE, the words written to a file)."""
    pytest.importorskip("argcomplete")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    words = {}
    for line in ("ductjax wo", "ductjax gsa s.toml --n-"):
        out = tmp_path / "words"
        r = subprocess.run(
            [sys.executable, "-m", "ductjax"],
            env=env
            | {
                "PYTHONPATH": str(ROOT),
                "_ARGCOMPLETE": "1",
                "_ARGCOMPLETE_IFS": "\n",
                "COMP_LINE": line,
                "COMP_POINT": str(len(line)),
                "_ARGCOMPLETE_STDOUT_FILENAME": str(out),
            },
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        words[line] = out.read_text().split()
    assert words["ductjax wo"] == ["worst-case"]
    assert words["ductjax gsa s.toml --n-"] == ["--n-base"]
