"""Write docs/study-file.md, the study-file reference, from the declarations in the code.

    python studies/make_study_docs.py            # rewrite docs/study-file.md
    python studies/make_study_docs.py --check    # exit 1 if the file is not what it writes

The keys, their defaults and types come from the code: the parameters of ``[platform]``,
``[brush]``, ``[sensor]`` and ``[gains]`` (unit, bound, default and meaning) from
``ductjax.model.params.PARAMETERS``; the other sections' keys and defaults from the dataclasses of
``ductjax.model.config``; the paths from ``ductjax.model.reference.PATHS``; the distributions from
``ductjax.model.distributions.DISTRIBUTIONS``; the requirement metrics and their units from
``ductjax.model.metrics``. What the code does not declare (the unit, bound and meaning of a key
outside the parameters) is in :data:`NOTES` below; a key without a note stops the script,
naming it. Not imported by the package: nothing at run time depends on it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from ductjax.model import config as C
from ductjax.model.distributions import DISTRIBUTIONS
from ductjax.model.metrics import METRIC_NAMES, METRIC_UNITS
from ductjax.model.params import FINITE, NONNEG, PARAMETERS, POSITIVE, STREAM_ORDER, section_keys
from ductjax.model.reference import PATHS

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "study-file.md"

#: (section, key) -> (unit, allowed values, meaning) of every key that is not a parameter.
#: Reference paths are keyed ("reference.<kind>", key).
NOTES: dict[tuple[str, str], tuple[str, str, str]] = {
    ("study", "name"): (
        "",
        "a file name: no `/`, `\\`, leading `.` or control characters, ≤ 200 bytes",
        "names the results folder and file; default: the study file's stem",
    ),
    ("study", "seed"): ("", "0 … 2³² − 1", "the root of every random stream (docs/model.md §8)"),
    ("study", "n_samples"): (
        "",
        "1 … 2³² − 1",
        "Monte Carlo samples per controller (the cap, with `stop_when`)",
    ),
    ("study", "controllers"): (
        "",
        'built-in names or `"module:attribute"`, distinct, ≥ 1',
        "the controllers compared on the same draws; the first is the baseline of every "
        'paired statistic (docs/model.md §4, "Controllers")',
    ),
    ("study", "controller_path"): (
        "",
        "a folder",
        'where `"module:attribute"` controllers are imported from; default: the study '
        "file's folder (a relative path is taken from there)",
    ),
    ("study", "chunk_size"): (
        "",
        "≥ 1",
        "samples per committed chunk (the unit of resumption); changes no result",
    ),
    ("study", "trace_samples"): (
        "",
        "≥ 0",
        "samples 0 … trace_samples − 1 keep their full signals in `/traces` (clamped to n_samples)",
    ),
    ("study", "trace_every"): (
        "",
        "≥ 1",
        "keep every trace_every-th control step of the signals and of `/errors`",
    ),
    ("study", "store_errors"): (
        "",
        "true, false",
        "write the position error of every sample, `/errors/<controller>/e_pos`",
    ),
    ("study", "dtype"): (
        "",
        '"float64", "float32"',
        "the engine's float type (float32: pos_rms within 1% of float64)",
    ),
    ("study", "out"): (
        "",
        "a path",
        'the results file; "" means `results/<name>/<name>.h5` (`--out` overrides it)',
    ),
    ("study", "stop_when"): (
        "",
        "one of the two forms below",
        "stop `run` once precise enough; `n_samples` is then the cap (below)",
    ),
    ("study", "sampling"): (
        "",
        '"random", "sobol"',
        "independent draws, or scrambled Sobol points for the plant parameters (docs/model.md §15)",
    ),
    ("study", "qmc_replicates"): (
        "",
        "≥ 2",
        "independent scrambles of `sobol` (sample i is in scramble i mod R); the intervals "
        "come from their spread",
    ),
    ("time", "horizon"): (
        "s",
        "> 0, a whole number of control periods, ≥ 3 of them",
        "the simulated time T",
    ),
    ("time", "control_dt"): ("s", "> 0", "the control period Δt (docs/model.md §5)"),
    ("time", "substeps"): ("", "≥ 1", "RK4 steps per control period"),
    ("sensitivity", "metric"): (
        "",
        "a metric",
        "J = the mean of this metric over the study's samples",
    ),
    ("sensitivity", "fd_step"): (
        "1",
        "> 0",
        "relative step of the central-difference check of dJ/dg",
    ),
    ("sensitivity", "fd_samples"): (
        "",
        "≥ 0",
        "samples 0 … fd_samples − 1 carry the finite-difference check; 0 means all",
    ),
    ("tuning", "controller"): (
        "",
        "a controller of `[study] controllers`",
        'the controller tuned; "" means the last one',
    ),
    ("tuning", "metric"): ("", "a metric", "the metric whose mean + CVaR is minimised"),
    ("tuning", "steps"): ("", "≥ 1", "Adam steps"),
    ("tuning", "learning_rate"): ("1", "> 0", "Adam's step in log-gain space"),
    ("tuning", "n_train"): ("", "≥ 1", "training samples 0 … n_train − 1"),
    ("tuning", "n_heldout"): (
        "",
        "≥ 1",
        "held-out samples n_train … n_train + n_heldout − 1, for the evaluation",
    ),
    ("tuning", "cvar_weight"): (
        "1",
        "≥ 0",
        "objective = mean + cvar_weight · CVaR₀.₉ + effort_weight · mean effort",
    ),
    ("tuning", "effort_weight"): ("1/(N² m s)", "≥ 0", "the weight of the control effort"),
    ("requirements", "confidence"): (
        "1",
        "(0, 1)",
        "the confidence of every interval and certificate",
    ),
    ("requirements", "target_p_fail"): (
        "1",
        "(0, 1)",
        'ε of "p_fail ≤ ε is certified"',
    ),
    ("worst_case", "sigma_box"): (
        "std devs",
        "> 0, ≤ 8",
        "a normal parameter's box is mean ± sigma_box std",
    ),
    ("worst_case", "n_starts"): (
        "",
        "≥ 1",
        "ascent starts: the file's worst Monte Carlo samples, then random points",
    ),
    ("worst_case", "steps"): ("", "≥ 1", "projected Adam steps per start"),
    ("worst_case", "learning_rate"): (
        "1",
        "> 0",
        "Adam's step on box-normalised coordinates u ∈ [0, 1]",
    ),
    ("worst_case", "n_disturbances"): (
        "",
        "≥ 1",
        "R brush-disturbance draws shared by every candidate plant; a plant is judged by the worst",
    ),
    ("worst_case", "margin_starts"): (
        "",
        "≥ 1",
        "starts of the cheaper search inside each bisection step of `margin`",
    ),
    ("worst_case", "margin_steps"): ("", "≥ 1", "its steps"),
    ("rare", "p0"): ("1", "1/k, k ≥ 2 an integer", "the conditional probability of a level"),
    ("rare", "n_per_level"): ("", "a multiple of 1/p0, ≥ 2", "samples per level N"),
    ("rare", "max_levels"): ("", "≥ 1", "levels at most, the Monte Carlo level included"),
    ("rare", "seed"): (
        "",
        "0 … 2³² − 1",
        "the seed of the proposals and of level 0",
    ),
    ("rare", "spread"): (
        "1",
        "> 0",
        "std of the component-wise proposal, in standard-normal space",
    ),
    ("rare", "key_redraw"): (
        "1",
        "[0, 1]",
        "probability that a chain move redraws the brush-disturbance key",
    ),
    ("rare", "curve_down_to"): (
        "1",
        "(0, 1]",
        "run levels past the limit down to this probability, for the P(fail) curve only",
    ),
    ("reference.paper_sine", "speed"): ("m/s", "> 0", "v_r, the speed along X"),
    ("reference.paper_sine", "amplitude"): ("m", "finite", "A, p_r(t) = (v_r t, A sin(2πt/P))"),
    ("reference.paper_sine", "period"): ("s", "> 0", "P"),
    ("reference.line", "speed"): ("m/s", "> 0", "v_r"),
    ("reference.line", "heading"): ("rad", "finite", "h, p_r(t) = v_r t (cos h, sin h)"),
    ("reference.circle", "radius"): ("m", "> 0", "R"),
    ("reference.circle", "speed"): ("m/s", "> 0", "v_r"),
    ("reference.circle", "turn"): ("", '"left", "right"', "counter-clockwise or clockwise"),
    ("reference.figure_eight", "size"): (
        "m",
        "> 0",
        "a, the half-width: the lemniscate spans [−a, a] × [−a/2, a/2]",
    ),
    ("reference.figure_eight", "period"): ("s", "> 0", "P, one figure eight"),
    ("reference.duct_route", "segments"): (
        "m",
        "n ≥ 1 lengths, each longer than its corners' cut-backs",
        "L_1 … L_n, vertex to vertex, the first along +X",
    ),
    ("reference.duct_route", "turns"): (
        "",
        'n − 1 of "left", "right"',
        "the 90° turn at each inner vertex",
    ),
    ("reference.duct_route", "radius"): (
        "m",
        "> 0",
        "R, the smallest radius of curvature of each C² corner",
    ),
    ("reference.duct_route", "speed"): ("m/s", "> 0", "v_r"),
    ("reference.duct_route", "duct_width"): (
        "m",
        "≥ 0 and ≤ 2 radius (0: no walls)",
        "w, the duct's inner width about the path: the wall_left, wall_right and "
        "wall_clearance signals of the requirement formulas (docs/model.md §16)",
    ),
    ("reference.pivot_turn", "speed"): ("m/s", "> 0", "v_r"),
    ("reference.pivot_turn", "approach"): ("s", "≥ 0", "straight drive before braking"),
    ("reference.pivot_turn", "ramp_time"): ("s", "> 0", "braking and accelerating time"),
    ("reference.pivot_turn", "turn_time"): ("s", "> 0", "the turn on the spot (v_ref = 0)"),
    ("reference.pivot_turn", "angle"): ("rad", "≠ 0", "the turn, + = left"),
}

#: The sections of a study file, with what reads them.
SECTION_USE = {
    "study": "what to run and what to keep",
    "time": "the time grid (docs/model.md §5)",
    "reference": "the path to track (docs/model.md §3, docs/paths.md)",
    "platform": "the true robot (docs/model.md §2, §6, §11)",
    "brush": "the brush arm and its disturbance (docs/model.md §2, §6)",
    "sensor": "Gaussian noise on what the controller measures (docs/model.md §11)",
    "gains": "the controller gains shared by name (docs/model.md §4)",
    "uncertainty": "the parameters drawn per sample (docs/model.md §8)",
    "sensitivity": "`ductjax sensitivity`",
    "tuning": "`ductjax tune`",
    "requirements": "the verdicts of `ductjax run` and `ductjax verify` (docs/model.md §12)",
    "worst_case": "`ductjax worst-case` and `ductjax margin` (docs/model.md §13)",
    "rare": "`ductjax rare` (docs/model.md §14)",
}

#: The dataclass of each section that is parsed with ``config._parse_section``.
SECTION_CLASSES = {
    "study": C.StudySection,
    "time": C.TimeSection,
    "sensitivity": C.SensitivitySection,
    "tuning": C.TuningSection,
    "worst_case": C.WorstCaseSection,
    "rare": C.RareSection,
}

_BOUNDS = {POSITIVE: "> 0", NONNEG: "≥ 0", FINITE: "finite", None: "true, false"}


def _value(v) -> str:
    """A default as it is written in a study file."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf"
        return repr(v) if abs(v) >= 1e-4 or v == 0 else f"{v:g}"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if v is None:
        return "unset"
    return str(v)


def _type(v) -> str:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, int):
        return "int"
    if isinstance(v, float) or v is None:
        return "float"
    if isinstance(v, str):
        return "str"
    if isinstance(v, tuple):
        return f"list of {_type(v[0]) if v else 'str'}"
    return type(v).__name__


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _note(section: str, key: str) -> tuple[str, str, str]:
    try:
        return NOTES[section, key]
    except KeyError:
        raise SystemExit(
            f"make_study_docs: [{section}] {key} has no entry in NOTES "
            f"(studies/make_study_docs.py): give its unit, allowed values and meaning"
        ) from None


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    head = "| key | type | default | unit | allowed | meaning |"
    return [head, "| --- | --- | --- | --- | --- | --- |"] + [
        "| " + " | ".join(_cell(c) for c in row) + " |" for row in rows
    ]


def _dataclass_rows(section: str, cls: type) -> list[tuple[str, ...]]:
    rows = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        unit, allowed, meaning = _note(section, f.name)
        shown = "the file's stem" if (section, f.name) == ("study", "name") else _value(default)
        if section == "study" and f.name == "stop_when":
            rows.append((f"`{f.name}`", "inline table", "unset", unit, allowed, meaning))
            continue
        if section == "study" and f.name == "controller_path":
            shown = "the study file's folder"
        if section == "tuning" and f.name == "controller":
            shown = '"" (the last controller)'
        rows.append((f"`{f.name}`", _type(default), shown, unit, allowed, meaning))
    return rows


def _param_rows(section: str) -> list[tuple[str, ...]]:
    rows = []
    for key in section_keys(section):
        p = PARAMETERS[key]
        allowed = _BOUNDS[p.bound] + (", or inf (off)" if p.inf_ok else "")
        rows.append((f"`{key}`", _type(p.default), _value(p.default), p.unit, allowed, p.doc))
    return rows


def _intro() -> list[str]:
    return (
        [
            "# The study file",
            "",
            "<!-- Generated by `python studies/make_study_docs.py` from the declarations in",
            "ductjax/model/params.py, ductjax/model/config.py, ductjax/model/reference.py, ductjax/model/distributions.py",
            "and ductjax/model/metrics.py; do not edit by hand (tests/test_study_file_doc.py checks it). -->",
            "",
            "A study file (TOML) is the one input of every command that simulates. Every key is",
            "optional: an empty file is the paper's setup. An unknown section or key, a wrong type or",
            "a value outside its bounds is refused before anything runs or is written, with one line",
            "`ductjax: error: ...` that names the key, and exit status 2; no output file is created or",
            "changed. `ductjax.load_study` reads the same file (or a dict of the same shape) from",
            "Python, and a results file's `config` attribute holds the resolved study, every default",
            "filled in (docs/results-format.md).",
            "",
            'Units are SI; "1" marks a dimensionless number. "allowed" is checked on the value',
            "given; for a parameter drawn in `[uncertainty]`, on every value its distribution can",
            "draw (below).",
            "",
            "| section | for |",
            "| --- | --- |",
        ]
        + [f"| `[{s}]` | {SECTION_USE.get(s, '')} |" for s in C._SECTIONS]
        + [""]
    )


def _stop_when() -> list[str]:
    return [
        '**`stop_when`.** `stop_when = { metric = "pos_rms", ci_halfwidth = 0.001 }` (a metric,',
        "and a half-width > 0 in its unit) stops `ductjax run` after the first chunk at which the",
        "95% interval of that metric's mean (the one of `/summary`: the bootstrap, or under Sobol",
        "sampling the Student t over the scrambles) is at most 0.001 wide on each side for every",
        'controller; `stop_when = { requirement = "pos_max", p_fail_upper = 0.01 }` (a metric',
        'of `[requirements]`, or "all"; a probability in (0, 1)) after the first chunk at which',
        "every controller is certified (exact one-sided upper bound at `[requirements]",
        "confidence` below 0.01) or shown uncertifiable (exact two-sided lower bound above it).",
        "The criterion is checked on the committed samples 0 … k − 1 at each chunk end k, so it",
        "depends only on (seed, chunk_size): a resumed study stops where the uninterrupted run",
        "stops. It is not part of the study's fingerprint: it changes how many of the same",
        "samples run, not the samples. The results file's root `n_samples` is the number used;",
        "`n_samples_cap`, `stop_when` and `stop_reason` say why (docs/results-format.md).",
        "Commands that read the study's samples from the study file, such as `sensitivity`,",
        "still take `n_samples`, the cap.",
        "",
    ]


def render() -> str:
    """The text of docs/study-file.md."""
    lines = _intro()
    for section in C._SECTIONS:
        lines += [f"## `[{section}]`", ""]
        if section in SECTION_CLASSES:
            lines += _table(_dataclass_rows(section, SECTION_CLASSES[section])) + [""]
            if section == "study":
                lines += _stop_when()
        elif section == "reference":
            lines += _reference()
        elif section in ("platform", "brush", "sensor", "gains"):
            lines += _params_section(section)
        elif section == "uncertainty":
            lines += _uncertainty()
        elif section == "requirements":
            lines += _requirements()
        else:
            raise SystemExit(f"make_study_docs: no rule for section [{section}]")
    lines += _checks()
    return "\n".join(lines).rstrip("\n") + "\n"


def _params_section(section: str) -> list[str]:
    out = _table(_param_rows(section)) + [""]
    if section == "platform":
        out += [
            "`load_transfer` and `tau_max` pick a model (docs/model.md §11); with their",
            "defaults every result is bit for bit the one without them.",
            "",
        ]
    if section == "gains":
        out += [
            "A controller reads the gains it names from `[gains]` (backstepping: k1 … k4; the",
            'I-PD: all eight). A `"module:attribute"` controller\'s own gains, those not named',
            "here, are set in a table of its own, `[gains.<controller name>]`, with the",
            'controller\'s defaults for the rest (docs/model.md §4, "Controllers"); the',
            "built-ins have none.",
            "",
        ]
    return out


def _reference() -> list[str]:
    kinds = ", ".join(f'`"{k}"`' for k in PATHS)
    out = _table(
        [("`kind`", "str", '"paper_sine"', "", kinds, "the path; the other keys are its own")]
    ) + ["", "docs/paths.md shows each path and what the controllers do on it.", ""]
    for kind, cls in PATHS.items():
        out += [f'### `kind = "{kind}"`', ""]
        out += _table(_dataclass_rows(f"reference.{kind}", cls)) + [""]
    return out


def _uncertainty() -> list[str]:
    forms = ", ".join(f"`{{ {d} = {c.form} }}`" for d, c in DISTRIBUTIONS.items())
    drawn = ", ".join(f"`{k}`" for k in STREAM_ORDER)
    default = ", ".join(f"`{u.name}` {u.describe()}" for u in C.DEFAULT_UNCERTAINTY)
    return [
        "`<parameter> = { <distribution> = [numbers] }`, one entry per parameter drawn per",
        f"sample. The parameters that can be drawn: {drawn} (the `[platform]` and `[brush]`",
        "keys but the two switches). The distributions:",
        f"{forms} (docs/model.md §8). A parameter not listed is at its `[platform]` or",
        "`[brush]` value in every sample.",
        "",
        f"Without the table, the default: {default}. An empty table draws nothing: every",
        "sample runs at the nominal values.",
        "",
        "Every value a distribution can draw must keep its parameter's bound: a parameter",
        "that must be > 0 or ≥ 0 takes a `uniform` or `truncated_normal` whose lo keeps it, a",
        "`lognormal` (always > 0), or a `normal` with std = 0; a `normal` with std > 0 is",
        "refused there. `|cm_offset|` must stay below half the smallest `track` that can be",
        "drawn.",
        "",
    ]


def _requirements() -> list[str]:
    metrics = [m for m in METRIC_NAMES if m != "status"]
    rows = [
        (f"`{m}`", "float", "unset", METRIC_UNITS[m], "> 0", f"the largest acceptable {m}")
        for m in metrics
    ]
    req = C.RequirementsSection()
    for key in ("confidence", "target_p_fail"):
        unit, allowed, meaning = _note("requirements", key)
        rows.append((f"`{key}`", "float", _value(getattr(req, key)), unit, allowed, meaning))
    return (
        [
            "`<metric> = limit`: a sample fails a requirement where its metric exceeds the",
            "limit (or it is not ok). A table must name at least one requirement; a study",
            "without the table has no verdicts and its results file no `/requirements`.",
            "",
        ]
        + _table(rows)
        + [
            "",
            '`[requirements.<name>]` with one key, `formula = "..."`: a requirement as a',
            "signal temporal logic formula over the per-control-step signals (docs/model.md",
            '§16, "Requirements as formulas"); a sample fails it where its robustness ρ < 0',
            "(or it is not ok). `<name>` is a word of letters, digits and `_`, not `all`.",
            "",
        ]
    )


def _checks() -> list[str]:
    return [
        "## Further checks",
        "",
        "- `[reference] period` and `speed` must be > 0; the horizon must hold at least 3",
        "  control periods (the steady-state window of pos_ss is t ≥ 2T/3), and",
        "  horizon / control_dt must be finite.",
        "- `[study] n_samples` ≤ 2³² − 1, the range of the sample indices (docs/model.md §8);",
        "  `[tuning] n_train + n_heldout` too.",
        '- A `"module:attribute"` controller is imported and one step traced with the study\'s',
        "  parameters, so that a wrong signature is one line before anything runs.",
        "- The study file must be a UTF-8 TOML file (a byte order mark at its head is",
        "  allowed); a folder, a binary or a Latin-1 file is refused by name.",
        "- A study too large for the machine (memory, disk or run time) is refused by `run`",
        '  and `simulate` unless `--force` (docs/model.md §9, "Sizes").',
        "",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the file is out of date")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.exists() or OUT.read_text(encoding="utf-8") != text:
            print(f"{OUT.relative_to(ROOT)} is out of date: run {Path(__file__).name}")
            return 1
        return 0
    OUT.write_text(text, encoding="utf-8")
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
