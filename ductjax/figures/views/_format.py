"""How the views write numbers and tables: display units (mm, degrees), significant digits
without exponents, integer counts as integers, and the small HTML pieces every section uses."""

from __future__ import annotations

import html
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "limit_text",
    "display_unit",
    "metric_unit",
    "param_unit",
    "headed",
    "shown",
    "num",
    "count",
    "qty",
    "pct",
    "esc",
    "swatch",
    "table",
    "section",
    "figures_html",
    "groups",
    "meaningful",
]

#: stored SI unit -> (display unit, factor): lengths in mm, angles in degrees
_DISPLAY = {
    "m": ("mm", 1e3),
    "rad": ("deg", 180.0 / math.pi),
    "m/s": ("mm/s", 1e3),
    "rad/s": ("deg/s", 180.0 / math.pi),
    "1": ("", 1.0),
}


def display_unit(unit: str) -> tuple[str, float]:
    """(the unit a table shows, the factor from the stored unit ``unit`` to it)."""
    return _DISPLAY.get(unit, (unit, 1.0))


def metric_unit(m: str) -> str:
    """The stored unit of metric ``m`` ("" if unknown)."""
    from ductjax.model.metrics import METRIC_UNITS

    return METRIC_UNITS.get(m, "")


def param_unit(p: str) -> str:
    """The unit of plant parameter ``p`` ("" if unknown)."""
    from ductjax.model.params import units

    return units().get(p, "")


def headed(name: str, unit: str) -> str:
    """A table header or row name with its display unit: "pos_rms [mm]"."""
    u = display_unit(unit)[0]
    return f"{esc(name)} [{esc(u)}]" if u else esc(name)


def shown(v: Any, unit: str, sig: int = 3) -> str:
    """A value stored in ``unit``, in its display unit (no unit written)."""
    try:
        return num(float(v) * display_unit(unit)[1], sig)
    except (TypeError, ValueError):
        return num(v, sig)


def esc(x: Any) -> str:
    return html.escape(str(x))


def num(v: Any, sig: int = 3) -> str:
    """``v`` with ``sig`` significant digits, in positional notation from 1e-4 to 1e6 (no
    exponent), "–" for a missing value; a string is returned escaped."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return esc(v) if v not in (None, "") else "–"
    if math.isnan(v):
        return "–"
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    if v == 0:
        return "0"
    mag = math.floor(math.log10(abs(float(f"{v:.{sig - 1}e}"))))
    if -4 <= mag < 6:
        text = f"{v:.{max(sig - 1 - mag, 0)}f}"
        text = text.rstrip("0").rstrip(".") if "." in text else text  # as %g: no 12.0
        return text.replace("-", "−")
    return f"{v:.{sig - 1}e}".replace("-", "−")


def count(v: Any) -> str:
    """An integer count (a float such as a mean cost rounded to the nearest integer)."""
    try:
        return str(round(float(v)))
    except (TypeError, ValueError, OverflowError):
        return "–"


def qty(v: Any, unit: str, sig: int = 3) -> str:
    """A value in the stored unit ``unit`` for prose, in its display unit ("26.5 mm")."""
    shown, k = display_unit(unit)
    try:
        v = float(v) * k
    except (TypeError, ValueError):
        return esc(v)
    return f"{num(v, sig)} {shown}".rstrip()


def limit_text(name: str, limit: Any, metric: str | None = None) -> str:
    """A requirement on a metric, as the page writes it: "pos_max ≤ 50 mm" (the limit in the
    unit of ``metric``, the requirement's own name by default)."""
    return f"{esc(name)} ≤ {qty(limit, metric_unit(metric or name))}"


def pct(p: Any, sig: int = 2) -> str:
    """A share as a percentage ("86 %", "0.31 %")."""
    try:
        p = 100 * float(p)
    except (TypeError, ValueError):
        return "–"
    if not math.isfinite(p):
        return "–"
    return f"{num(p, sig) if p < 10 else round(p)} %"


def swatch(c: str) -> str:
    """The controller's colour and label."""
    from ductjax.figures.plots import color_of, label_of

    return f'<span class="swatch" style="background:{color_of(c)}"></span>{esc(label_of(c))}'


def table(
    head: Sequence[str],
    rows: Iterable[Sequence[str]],
    *,
    names: int = 1,
    id: str | None = None,
    keys: Iterable[int] = (),
) -> str:
    """An HTML table: ``head`` (HTML cells), ``rows`` (HTML cells); the first ``names``
    columns are left-aligned names, rows ``keys`` (indices) are bold."""
    keys = set(keys)

    def tr(cells: Sequence[str], tag: str, cls: str = "") -> str:
        out = "".join(
            f'<{tag} class="name">{c}</{tag}>' if j < names else f"<{tag}>{c}</{tag}>"
            for j, c in enumerate(cells)
        )
        return f"<tr{cls}>{out}</tr>"

    body = [tr(head, "th")] + [
        tr(r, "td", ' class="key"' if i in keys else "") for i, r in enumerate(rows)
    ]
    ident = f' id="{id}"' if id else ""
    return f"<table{ident}>\n" + "\n".join(body) + "\n</table>"


def figures_html(figs: Sequence[str]) -> str:
    return f'<div class="figures">\n{chr(10).join(figs)}\n</div>' if figs else ""


def section(
    title: str,
    *parts: str,
    figs: Sequence[str] = (),
    lead: str = "",
    after: Sequence[str] = (),
) -> str:
    """A report section: heading, the one-sentence lead, ``parts`` (tables and notes), its
    figures, then ``after`` (the folded details)."""
    head = f"<h2>{esc(title)}</h2>\n" + (f'<p class="lead">{lead}</p>\n' if lead else "")
    body = [p for p in parts if p] + [figures_html(figs)] + [p for p in after if p]
    return head + "\n".join(b for b in body if b)


def groups(tree: Mapping[str, Any] | None) -> dict[str, dict]:
    """The per-controller sub-groups of a group (its "attrs" entry left out)."""
    return {k: v for k, v in (tree or {}).items() if k != "attrs" and isinstance(v, Mapping)}


def meaningful(metric: str, config: Any) -> bool:
    """Whether the metric means anything in this study: ``sat_fraction`` counts the steps
    at the torque limit, and is 0 by construction without one (``tau_max`` = inf)."""
    if metric == "sat_fraction":
        tau_max = getattr(getattr(config, "plant", None), "tau_max", math.inf)
        return bool(np.isfinite(float(tau_max)))
    return metric != "status"
