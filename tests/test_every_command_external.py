"""A controller from outside the package, named ``"module:attribute"`` in the study file,
through every command of the command line (the example controller of studies/)."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import pytest

from ductjax.commands import main

ROOT = Path(__file__).resolve().parents[1]
EXTERNAL = "kinematic_backstepping:CONTROLLER"

STUDY = f"""
[study]
name = "ext"
n_samples = 8
chunk_size = 8
trace_samples = 1
controllers = ["backstepping", "{EXTERNAL}"]
[time]
horizon = 0.6
[uncertainty]
mu_y = {{ uniform = [0.4, 0.6] }}
cm_offset = {{ uniform = [-0.01, 0.01] }}
[requirements]
pos_max = 0.002
[sensitivity]
fd_samples = 2
[tuning]
controller = "kinematic_backstepping"
steps = 1
n_train = 4
n_heldout = 4
[worst_case]
n_starts = 2
steps = 1
n_disturbances = 1
margin_starts = 1
margin_steps = 1
[rare]
n_per_level = 20
max_levels = 2
"""


@pytest.mark.slow
def test_an_external_controller_works_in_every_command(tmp_path, monkeypatch, capsys):
    shutil.copy(ROOT / "studies" / "kinematic_backstepping.py", tmp_path)
    study = tmp_path / "ext.toml"
    study.write_text(STUDY)
    monkeypatch.chdir(tmp_path)  # the results go to results/ext/ here
    out = tmp_path / "results" / "ext" / "ext.h5"
    for argv in (
        ["simulate", "ext.toml", "-q"],
        ["run", "ext.toml", "--no-report", "-q"],
        ["verify", "ext.toml", "-q"],
        ["info", str(out)],
        ["sensitivity", "ext.toml", "-q"],
        ["tune", "ext.toml", "-q"],
        ["gsa", "ext.toml", "--n-base", "2", "-q"],
        ["worst-case", "ext.toml", "-q", "--set", "worst_case.n_starts=1"]
        + ["--controller", "kinematic_backstepping", "--controller", "backstepping"],
        ["margin", "ext.toml", "--parameters", "1", "-q"],
        ["rare", "ext.toml", "-q"],
        ["report", str(out), "-q"],
    ):
        assert main(argv) == 0, (argv, capsys.readouterr().err[-2000:])
    with h5py.File(out) as f:
        groups = set(f)
        for g in ("metrics", "nominal", "summary", "sensitivity", "gsa", "worst_case", "margin"):
            assert "kinematic_backstepping" in f[g], g
        assert "kinematic_backstepping" in f["tuning"]
        assert "kinematic_backstepping" in f["summary/paired"]
    assert {"requirements", "rare"} <= groups
    assert (out.parent / "report.html").exists()
