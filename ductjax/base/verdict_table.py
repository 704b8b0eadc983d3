"""The requirement verdicts in words: the table that ``ductjax run``, ``verify`` and ``info``
print, from a ``/requirements`` tree (docs/results-format.md, "/requirements").

Plain Python over the tree's attributes, importing nothing, so that ``ductjax info`` prints it
with h5py alone; the statistics themselves are :mod:`ductjax.engine.verdicts`'.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["ALL", "NOT_CERTIFIABLE", "certification", "format_verdicts", "requirement_label"]

ALL = "all"  # the requirement "fails any one of them"
NOT_CERTIFIABLE = -1  # n_more when the observed rate is not below target_p_fail


def certification(attrs: Any) -> str:
    """The verdict of one requirement's attributes in words: "certified", "not certifiable"
    (the observed rate is not below the target) or "needs +N samples"."""
    more = int(attrs["n_more"])
    if attrs["certified"]:
        return "certified"
    return "not certifiable" if more == NOT_CERTIFIABLE else f"needs +{more} samples"


def requirement_label(name: str, attrs: Mapping[str, Any]) -> str:
    """A requirement as the table names it: ``pos_max <= 0.05`` for a limit [the metric's
    unit], the name alone for a formula (its robustness rho >= 0; the formula is listed
    under the table) and for "all"."""
    if name == ALL or attrs.get("formula"):
        return name
    return f"{name} <= {float(attrs['limit']):g}"


def format_verdicts(requirements: Mapping[str, Any]) -> str:
    """The verdict table, controller × requirement: p_fail [interval] and whether p_fail <
    target_p_fail is certified, then each formula's text and the paired comparisons, from the
    /requirements tree (as :func:`ductjax.engine.verdicts.requirements_tree` returns it or
    the store reads it back: ``{"attrs": {...}, controller: {requirement: {"attrs": {...}}},
    "paired": ...}``)."""
    attrs = requirements.get("attrs", {})
    ctrls = [str(c) for c in attrs.get("controllers", [])] or [
        c for c in requirements if c not in ("attrs", "paired")
    ]
    if not ctrls:
        return ""
    first = requirements[ctrls[0]]
    names = [str(r) for r in attrs.get("requirements", [])] or (
        [r for r in first if r not in ("attrs", ALL)] + [ALL]
    )
    a0 = first[names[0]]["attrs"]
    conf, eps = float(a0["confidence"]), float(a0["target_p_fail"])
    lines = [
        f"requirements: p_fail [{100 * conf:g}% Clopper-Pearson interval]; certified: the "
        f"one-sided {100 * conf:g}% upper bound is below {eps:g} (with no failure that takes "
        f"{int(a0['n_zero_fail'])} samples)"
    ]
    label = {r: requirement_label(r, first[r]["attrs"]) for r in names}
    cells = {}
    for r in names:
        for c in ctrls:
            a = requirements[c][r]["attrs"]
            tag = certification(a)
            cells[r, c] = f"{a['p_fail']:.4f} [{a['p_fail_lo']:.4f}, {a['p_fail_hi']:.4f}] {tag}"
    w0 = max(len("requirement"), *(len(v) for v in label.values())) + 2
    w = {c: max(len(c), *(len(cells[r, c]) for r in names)) + 3 for c in ctrls}
    lines.append(("  " + "requirement".ljust(w0) + "".join(c.ljust(w[c]) for c in ctrls)).rstrip())
    for r in names:
        lines.append(
            ("  " + label[r].ljust(w0) + "".join(cells[r, c].ljust(w[c]) for c in ctrls)).rstrip()
        )
    formulas = [r for r in names if r != ALL and first[r]["attrs"].get("formula")]
    if formulas:
        lines.append("  formulas (each holds where its robustness rho >= 0):")
        lines += [f"    {r}: {first[r]['attrs']['formula']}" for r in formulas]
    paired = requirements.get("paired", {})
    for c in [c for c in ctrls if c in paired]:
        base = str(paired[c][names[0]]["attrs"]["baseline"])
        lines.append(
            f"  paired, {c} against {base} (exact McNemar on the samples where exactly one fails):"
        )
        for r in names:
            a = paired[c][r]["attrs"]
            lines.append(
                f"    {label[r].ljust(w0)}only {base} fails: "
                f"{int(a['n_only_baseline_fails'])}, only {c} fails: "
                f"{int(a['n_only_controller_fails'])}, p = {a['mcnemar_p']:.3g}"
            )
    return "\n".join(lines)
