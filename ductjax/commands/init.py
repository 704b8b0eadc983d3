"""``ductjax init [--path duct_route] STUDY.toml``: a commented template study file to start
from (every key is explained in docs/model.md §9); ``ductjax run STUDY.toml`` runs it as it
is. Imports neither JAX nor the study code: the template is text."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main", "template"]

_HEAD = """\
# A ductjax study: {name}. Every key is optional; what is left out takes its default
# (docs/model.md §9 lists every section, key, unit and bound). Run it with
#     ductjax run {file}
# and change a key for one run without editing this file:
#     ductjax run {file} --set study.n_samples=64 --set time.horizon=20

[study]
name = {name_toml}          # the results go to results/{name}/{name}.h5
n_samples = 200          # Monte Carlo samples (each runs every controller)
seed = 0                 # the random draws follow from it
controllers = ["backstepping", "backstepping_ipd"]  # the first is the baseline

[time]
horizon = {horizon}          # [s] simulated time
control_dt = 0.01        # [s] control period
substeps = 10            # RK4 steps per control period
"""

_PATHS = {
    "paper_sine": """
# The reference path: the paper's sine, p_r(t) = (v_r t, A sin(2 pi t / P)).
[reference]
kind = "paper_sine"
speed = 0.1              # v_r [m/s]
amplitude = 0.5          # A [m]
period = 60.0            # P [s]
""",
    "duct_route": """
# The reference path: a duct run of straights joined by 90 degree corners (C2 fillets),
# driven at constant speed (docs/paths.md).
[reference]
kind = "duct_route"
segments = [1.5, 1.5, 1.5, 1.5]     # [m] vertex-to-vertex lengths of the straights
turns = ["left", "right", "left"]   # one turn per inner vertex
radius = 0.2             # [m] smallest radius of curvature of each corner
speed = 0.1              # [m/s]
""",
}

_HORIZON = {"paper_sine": "60.0", "duct_route": "70.0"}

_TAIL = """
# The uncertain plant parameters, drawn once per sample (docs/model.md §6, §8). Leaving the
# section out gives these defaults; a parameter not listed stays at its nominal value.
[uncertainty]
arm_length = { uniform = [0.15, 0.25] }      # [m] brush arm
mu_x = { uniform = [0.05, 0.15] }            # longitudinal friction coefficient
mu_y = { uniform = [0.3, 0.7] }              # lateral friction coefficient
arm_frequency = { uniform = [0.1, 0.5] }     # [Hz] brush arm oscillation
arm_phase = { uniform = [0.0, 6.283185307179586] }  # [rad]
cm_offset = { uniform = [-0.02, 0.02] }      # [m] centre-of-mass shift
pressing_force = { uniform = [10.0, 30.0] }  # [N] brush pressing force

# The requirements each run must meet, and the failure probability to certify
# (docs/model.md §12): `ductjax run` states the verdicts, `ductjax verify` rechecks them.
[requirements]
pos_max = 0.05           # [m] largest position error: the clearance to the duct's walls
pos_ss = 0.02            # [m] steady-state position error, over the last third of the run
confidence = 0.95        # of the exact (Clopper-Pearson) bounds
target_p_fail = 0.01     # at most one run in a hundred may fail
"""


def template(name: str, path: str = "paper_sine", file: str = "STUDY.toml") -> str:
    """The commented template study ``name`` on reference ``path`` (``paper_sine`` or
    ``duct_route``), as TOML text; ``file`` is the name its comments run."""
    head = _HEAD.format(name=name, name_toml=json.dumps(name), file=file, horizon=_HORIZON[path])
    return head + _PATHS[path] + _TAIL


def main(args: argparse.Namespace) -> int:
    out: Path = args.study
    if out.suffix != ".toml":
        print(f"ductjax: error: {out}: a study file ends in .toml", file=sys.stderr)
        return 2
    if out.exists() and not args.overwrite:
        print(
            f"ductjax: error: {out}: already exists; use --overwrite to replace it",
            file=sys.stderr,
        )
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(template(out.stem, args.path, str(out)), encoding="utf-8")
    print(f"wrote {out}")
    return 0
