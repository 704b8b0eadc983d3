"""Results groups as registered views: what the report knows about each group of a results file.

A :class:`View` declares one group (docs/results-format.md): its name, how its tree is read
from a :class:`~ductjax.store.Results`, the figures drawn from it (:class:`FigureSpec`), its
section of the report page, and the findings it adds to the verdict at the top of the page
(:class:`Finding`). :mod:`ductjax.figures.report` loops over :func:`registered` and names no group, so
a new analysis adds its part of the report by calling :func:`register` from its own module
(its command module, say) and edits nothing here or in the report::

    from ductjax.figures.views import FigureSpec, View, register

    register(View("my_group", "My analysis", figures=..., section=...))

The built-in views (the run's groups, the robustness analyses, the gain analyses) are
registered by the modules of this package, imported at the end of this file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from ductjax.figures.views._format import figures_html

__all__ = [
    "figures_html",
    "TOPICS",
    "FigureSpec",
    "Finding",
    "View",
    "register",
    "unregister",
    "registered",
    "view",
    "group_figures",
    "study_only",
]

#: the findings at the top of the report, in the order they are read; each topic is stated
#: once, by the first view (in :func:`registered` order) that has something to say on it
TOPICS = ("best", "requirements", "worst", "margin", "driver")


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """One figure of the report: its file stem, a one-sentence caption and how to draw it;
    ``group`` is the view it belongs to (set by :func:`ductjax.figures.report.report_figures`)."""

    name: str
    caption: str
    draw: Callable[[], Any]
    wide: bool = False
    group: str = ""


@dataclasses.dataclass(frozen=True)
class Finding:
    """One line of the verdict at the top of the report: its topic (one of :data:`TOPICS`)
    and its text (HTML, already escaped)."""

    topic: str
    html: str


def _extra(name: str) -> Callable[[Any], Any]:
    return lambda results: results.extra.get(name)


def _nothing(*_: Any) -> list:
    return []


def _no_section(*_: Any) -> str:
    return ""


@dataclasses.dataclass(frozen=True)
class View:
    """How the report reads and shows one results group.

    Attributes:
        name: the group's name (``/<name>`` of the results file).
        title: the heading of its section.
        read: results -> the group's tree (nested dicts, as
            :attr:`ductjax.store.Results.extra` holds it), empty or None when the file has
            none; default ``results.extra.get(name)``.
        figures: (tree, results) -> the figures it supports (nothing drawn yet).
        section: (tree, results, figures) -> the section's HTML, given the HTML of its drawn
            figures (in ``figures`` order); "" for no section.
        findings: (tree, results) -> the :class:`Finding` lines it adds to the verdict.
        holds: what the group holds, in the words of the report's first line ("the
            worst-case search (/worst_case)"), or (tree, results) -> those words; "" to
            say nothing.
        config_text: (tree, results, text) -> the resolved configuration shown on the page,
            given the stored config text (a view that changes what was judged rewrites it).
        order: its place on the page; the built-ins take 10 .. 100 (the nominal run last),
            a view without one goes after the built-in analyses and before the nominal run.
    """

    name: str
    title: str
    read: Callable[[Any], Any] | None = None
    figures: Callable[[Any, Any], list[FigureSpec]] = _nothing
    section: Callable[[Any, Any, list[str]], str] = _no_section
    findings: Callable[[Any, Any], list[Finding]] = _nothing
    holds: str | Callable[[Any, Any], str] = ""
    config_text: Callable[[Any, Any, str], str] | None = None
    order: float = 90.0

    def tree(self, results: Any) -> Any:
        """The group's tree in ``results``, or None when the file has none."""
        tree = (self.read or _extra(self.name))(results)
        return tree or None

    def held(self, tree: Any, results: Any) -> str:
        """What the group holds, in words ("" for nothing worth saying)."""
        return self.holds(tree, results) if callable(self.holds) else self.holds


_VIEWS: dict[str, View] = {}


def register(v: View, *, replace: bool = False) -> View:
    """Add ``v`` to the views the report shows; returns it.

    Raises:
        ValueError: a view of that group is registered already (and not ``replace``).
    """
    if v.name in _VIEWS and not replace and _VIEWS[v.name] is not v:
        raise ValueError(f"a view of /{v.name} is registered already")
    _VIEWS[v.name] = v
    return v


def unregister(name: str) -> None:
    """Remove the view of ``/<name>`` (no error if there is none)."""
    _VIEWS.pop(name, None)


def registered() -> list[View]:
    """Every registered view, in page order (by ``order``, then by registration)."""
    pos = {n: i for i, n in enumerate(_VIEWS)}
    return sorted(_VIEWS.values(), key=lambda v: (v.order, pos[v.name]))


def view(name: str) -> View:
    """The view of ``/<name>``.

    Raises:
        KeyError: no view of that group is registered.
    """
    if name not in _VIEWS:
        raise KeyError(f"no view of /{name} is registered (have: {', '.join(_VIEWS)})")
    return _VIEWS[name]


def study_only(config: Any, extra: Mapping[str, Any] | None = None) -> Any:
    """A :class:`~ductjax.store.Results` of ``config`` that holds no runs, only the groups
    ``extra``: what a command that computed one group hands its view."""
    from ductjax.store import Results

    ctrls = [c.name for c in config.controllers()]
    return Results(
        path=Path(f"{config.name}.h5"),
        config=config,
        attrs={"controllers": ctrls, "n_samples": 0},
        nominal={},
        samples={},
        metrics={},
        traces={},
        errors={},
        summary={},
        paired={},
        extra=dict(extra or {}),
    )


def group_figures(
    name: str,
    tree: Mapping[str, Any],
    out_dir: Any,
    *,
    fmt: str = "png",
    config: Any = None,
    results: Any = None,
) -> list[Path]:
    """Draw the figures of ``/<name>`` from ``tree`` on their own (for the command that
    computed the group; the report draws the same ones) into ``out_dir``; their paths.

    ``results``: the results file the group belongs to, if at hand; otherwise one of
    ``config`` holding only this group (:func:`study_only`)."""
    from ductjax.figures.report import save_figures

    if results is None:
        results = study_only(config, {name: tree})
    specs = view(name).figures(tree, results)
    return save_figures(specs, Path(out_dir), fmt)


def _load_builtins(modules: Iterable[str] = ("runs", "robust", "gains")) -> None:
    import importlib

    for m in modules:
        importlib.import_module(f"ductjax.figures.views.{m}")


_load_builtins()
