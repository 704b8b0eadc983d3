"""The figures and the one self-contained HTML page of a results file (``ductjax report``).

The report reads the results file only (docs/results-format.md); nothing is re-simulated. It
knows no results group by name: each group's view (:mod:`ductjax.figures.views`) says how its tree is
read, which figures it supports and what its section of the page shows, and this module
loops over the registered views, draws their figures (over processes,
:func:`draw_in_processes`), puts the verdict their findings state at the top and fills
``templates/report.html``. A group the file does not hold is skipped, piece by piece.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from string import Template
from typing import Any

from ductjax.figures import views
from ductjax.figures.views import FigureSpec
from ductjax.figures.views.runs import headline
from ductjax.model.config import StudyError

__all__ = [
    "FORMATS",
    "FigureSpec",
    "write_report",
    "write_figures_and_page",
    "report_figures",
    "headline",
    "report_is_current",
    "draw_in_processes",
    "save_figures",
]

FORMATS = ("png", "pdf", "svg")
_MIME = {"png": "image/png", "svg": "image/svg+xml"}


def report_figures(results) -> list[FigureSpec]:
    """Every figure the results file supports, in page order (nothing drawn yet): those of
    each registered view (:func:`ductjax.figures.views.registered`) whose group the file holds."""
    out: list[FigureSpec] = []
    for v in views.registered():
        tree = v.tree(results)
        if tree is not None:
            out += [dataclasses.replace(s, group=v.name) for s in v.figures(tree, results)]
    return out


# ----------------------------------------------------------------------------------------
# The page


def _and(items: list[str]) -> str:
    """'a', 'a and b', 'a, b and c'."""
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def _compared(results, present: list[tuple[views.View, Any]]) -> str:
    """The page's first line: the controllers, the path, and what the file holds (each
    view's ``holds``)."""
    from ductjax.figures.plots import label_of

    cfg = results.config
    ctrls = ", ".join(label_of(c) for c in results.controllers) or "no controllers"
    # the groups of every run (a view with its own ``read``) first, then the analyses
    ordered = sorted(present, key=lambda vt: vt[0].read is None)
    held = [h for v, tree in ordered if (h := v.held(tree, results))]
    what = f"The file holds {_and(held)}." if held else "The file holds no runs."
    return (
        html.escape(f"{ctrls} tracking the {cfg.reference_kind} path for {cfg.time.horizon:g} s. ")
        + what
    )


def _verdict(results, present: list[tuple[views.View, Any]]) -> str:
    """The verdict at the top of the page: one line per topic of :data:`views.TOPICS`, each
    from the first view in page order that states it, then any other view's topics."""
    said: dict[str, str] = {}
    for v, tree in present:
        for f in v.findings(tree, results):
            said.setdefault(f.topic, f.html)
    lines = [said[t] for t in views.TOPICS if t in said]
    lines += [h for t, h in said.items() if t not in views.TOPICS]
    if not lines:
        return "<p>This file holds no comparison.</p>"
    return "\n".join(f"<p>{line}</p>" for line in lines)


def _resolved_config(results, present: list[tuple[views.View, Any]] | None = None) -> str:
    """The stored config text, as each view that changes what was judged rewrites it."""
    text = str(results.attrs.get("config", ""))
    for v, tree in _present(results) if present is None else present:
        if v.config_text is not None:
            text = v.config_text(tree, results, text)
    return text


def _present(results) -> list[tuple[views.View, Any]]:
    """(view, tree) of every registered view whose group the file holds, in page order."""
    return [(v, t) for v in views.registered() if (t := v.tree(results)) is not None]


def render_html(results, figures: list[tuple[FigureSpec, Path]], fmt: str) -> str:
    """The report page, from the results and the figure files already written: the
    verdict, then each view's section with its own figures."""
    from importlib.resources import files

    present = _present(results)
    drawn: dict[str, list[str]] = {}
    for s, p in figures:
        drawn.setdefault(s.group, []).append(_figure_html(s, p, fmt))
    sections = [v.section(tree, results, drawn.pop(v.name, [])) for v, tree in present]
    names = {v.name for v in views.registered()}
    unknown = sorted(g for g in results.extra if g not in names)
    if unknown:  # a group of a newer ductjax, or of an analysis whose view is not loaded
        sections.append(
            '<p class="note">The file also holds '
            + ", ".join(f"<code>/{html.escape(g)}</code>" for g in unknown)
            + ", which no registered view shows.</p>"
        )
    # figures of no present view (drawn by a caller's own specs) still show, at the end
    rest = [f for figs in drawn.values() for f in figs]
    if rest:
        sections.append("<h2>Figures</h2>\n" + views.figures_html(rest))
    template = Template(
        files("ductjax.figures").joinpath("templates/report.html").read_text("utf-8")
    )
    return template.substitute(
        name=html.escape(results.config.name),
        compared=_compared(results, present),
        headline=_verdict(results, present),
        sections="\n".join(s for s in sections if s)
        or '<p class="note">Nothing to show: the file holds no runs.</p>',
        config=html.escape(_resolved_config(results, present)),
        provenance=_provenance(results.attrs),
        source=f"<code>{html.escape(results.path.name)}</code>",
    )


def _provenance(attrs: Mapping[str, Any]) -> str:
    keys = (
        "ductjax_version",
        "jax_version",
        "seed",
        "n_samples",
        "dtype",
        "created",
        "backend",
        "devices",
        "wall_time_s",
        "schema",
    )
    rows = []
    for k in keys:
        if k in attrs:
            v = attrs[k]
            v = f"{float(v):.1f} s" if k == "wall_time_s" else str(v)
            rows.append(f'<tr><th class="name">{k}</th><td class="name">{html.escape(v)}</td></tr>')
    return "<table>\n" + "\n".join(rows) + "\n</table>"


def _figure_html(spec: FigureSpec, path: Path, fmt: str) -> str:
    cap = html.escape(spec.caption)
    cls = ' class="wide"' if spec.wide else ""
    if fmt in _MIME:
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        body = f'<img src="data:{_MIME[fmt]};base64,{data}" alt="{cap}">'
    else:  # pdf: browsers cannot show it inline everywhere, so link the file next to the page
        body = f'<p><a href="{html.escape(path.name)}">{html.escape(path.name)}</a></p>'
    return (
        f'<figure id="{spec.name}"{cls}>\n{body}\n<figcaption><b>{spec.name}.</b> {cap}'
        "</figcaption>\n</figure>"
    )


def write_figures_and_page(
    results, out_dir: str | os.PathLike, fmt: str = "png", *, processes: int | None = None
) -> tuple[Path, list[Path]]:
    """Draw every figure of ``results`` (a :class:`~ductjax.store.Results` or a file path)
    into ``out_dir`` as ``fmt`` and write ``report.html`` there; returns (page, figures).

    ``processes``: how many processes draw the figures (see :func:`draw_in_processes`);
    None: one per core this process may run on."""
    from ductjax.store import open_results, remove_stale_temporaries, replacing

    if fmt not in FORMATS:
        raise StudyError(f"--format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if isinstance(results, (str, os.PathLike)):
        results = open_results(results)
    from ductjax.figures.plots import use_controllers

    use_controllers(results.controllers, results.labels)  # each name's fixed colour
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        specs = report_figures(results)
        written = list(zip(specs, save_figures(specs, out_dir, fmt, processes=processes)))
        page = out_dir / "report.html"
        remove_stale_temporaries(page)  # of reports killed before they were renamed
        with replacing(page) as tmp:
            tmp.write_text(render_html(results, written, fmt), encoding="utf-8")
    except OSError as exc:
        raise StudyError(f"{out_dir}: cannot write the report: {exc.strerror or exc}") from exc
    return page, [p for _, p in written]


def save_figures(
    specs: list[FigureSpec], out_dir: Path, fmt: str, *, processes: int | None = None
) -> list[Path]:
    """Draw each figure into ``out_dir/<name>.<fmt>`` (:func:`draw_in_processes`); their paths."""
    from ductjax.figures.plots import save_figure

    paths = [out_dir / f"{s.name}.{fmt}" for s in specs]
    draw_in_processes(lambda i: save_figure(specs[i].draw(), paths[i]), len(specs), processes)
    return paths


def _die_with(parent: int) -> None:
    """Have the kernel kill this (forked) process when ``parent`` ends, however it ends: a
    command that leaves at once on Ctrl-C (commands/_interrupt.py) kills no child itself.
    Linux's ``PR_SET_PDEATHSIG``; a parent already gone ends the child now."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - no prctl: the parent kills us
        return
    if os.getppid() != parent:
        os._exit(1)


def draw_in_processes(draw: Callable[[int], Any], n: int, processes: int | None = None) -> None:
    """Call ``draw(i)`` once for each i in 0 .. n-1, over up to ``processes`` processes.

    Drawing is single-threaded Python (matplotlib's layout and Agg rendering take most of a
    report's time), so on Linux with several cores the figures are shared with forked
    copies of this process. The figure numbers wait in a pipe, each process reads the next
    one (a 4-byte read from a pipe is atomic, so no lock is held that a dying child could
    keep), and each child says through a pipe of its own which figures it finished. The
    children inherit the figures' data (nothing is pickled), touch neither JAX nor the
    results file, run with SIGINT and SIGTERM blocked (an interrupt is this process's to
    handle: it then kills them) and leave with ``os._exit``. Whatever a child did not
    report finished (it failed or was killed) is drawn here, afterwards, so an error
    surfaces as it would without the children and no figure is ever missing. With
    ``processes`` 1, on another platform or without ``os.fork``, everything is drawn here,
    in order.

    Args:
        draw: draws figure i and writes its file.
        n: the number of figures (at most 16384, what the pipe holds).
        processes: at most this many processes in all, this one included; None: one per
            core this process may run on.

    Raises:
        ValueError: ``processes`` is not a positive int.
    """
    import sys
    import warnings

    if processes is not None and (
        not isinstance(processes, int) or isinstance(processes, bool) or processes < 1
    ):
        raise ValueError(f"processes: must be a positive int or None, got {processes!r}")
    from ductjax.base.jaxsetup import usable_cores

    want = usable_cores() if processes is None else processes
    workers = min(want, n) - 1
    if workers < 1 or sys.platform != "linux" or not hasattr(os, "fork") or n > 16384:
        for i in range(n):
            draw(i)
        return
    import contextlib
    import signal
    import struct

    queue, fill = os.pipe()
    os.write(fill, struct.pack(f"{n}i", *range(n)))
    os.close(fill)  # before any fork: a read past the last figure then returns b""

    def take() -> int | None:
        data = os.read(queue, 4)
        return struct.unpack("i", data)[0] if data else None

    quiet = {signal.SIGINT, signal.SIGTERM}
    sys.stdout.flush()
    sys.stderr.flush()
    children: list[tuple[int, int]] = []  # (pid, read end of its pipe)
    mine: set[int] = set()
    done: set[int] = set()
    parent = os.getpid()
    try:
        for _ in range(workers):
            r, w = os.pipe()
            pid = -1
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, quiet)
            try:
                with warnings.catch_warnings():
                    # JAX warns at every fork of a process that started its backend; the
                    # child never calls JAX.
                    warnings.simplefilter("ignore", RuntimeWarning)
                    warnings.simplefilter("ignore", DeprecationWarning)
                    pid = os.fork()
                if pid == 0:  # the child: draw, report each finished figure, never return
                    status = 0
                    try:
                        _die_with(parent)
                        os.close(r)
                        while (i := take()) is not None:
                            draw(i)
                            os.write(w, struct.pack("i", i))
                    except BaseException:  # the parent draws what is left, and raises there
                        status = 1
                    os._exit(status)
            finally:  # in this process only (the child left with os._exit), and also when
                # an interrupt lands between the fork and here: the child is recorded
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
                os.close(w)
                if pid > 0:
                    children.append((pid, r))
                else:  # the fork failed
                    os.close(r)
        while (i := take()) is not None:
            draw(i)
            mine.add(i)
    except BaseException:
        for pid, _ in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        raise
    finally:
        os.close(queue)
        interrupted = None
        for pid, r in children:  # every child is waited for, even if interrupted meanwhile
            with os.fdopen(r, "rb") as fh:
                data = b""
                while True:
                    try:
                        data += fh.read()
                        os.waitpid(pid, 0)
                        break
                    except KeyboardInterrupt as exc:
                        interrupted = exc
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(pid, signal.SIGKILL)
            done.update(struct.unpack(f"{len(data) // 4}i", data[: len(data) // 4 * 4]))
        if interrupted is not None:
            raise interrupted
    for i in sorted(set(range(n)) - done - mine):  # a child's that it did not finish
        draw(i)


def report_is_current(path: str | os.PathLike, out_dir: str | os.PathLike | None = None) -> bool:
    """Whether ``report.html`` in ``out_dir`` (default: the folder of the results file
    ``path``) was written after the results file last changed, i.e. is finished and up to
    date; a report interrupted before its page was renamed into place is not."""
    path = Path(path)
    page = (path.parent if out_dir is None else Path(out_dir)) / "report.html"
    try:
        return page.stat().st_mtime_ns >= path.stat().st_mtime_ns
    except FileNotFoundError:
        return False


def write_report(
    results, out_dir: str | os.PathLike, fmt: str = "png", *, processes: int | None = None
) -> Path:
    """Write every figure the results support and ``report.html`` into ``out_dir``.

    Args:
        results: a :class:`ductjax.store.Results` or the path of a results file.
        out_dir: where the figures and the page go (created if needed).
        fmt: the figure format, one of ``png``, ``pdf``, ``svg``. PNG and SVG are embedded in
            the page; PDF files are linked from it.
        processes: how many processes draw the figures; None: one per usable core.

    Returns:
        The path of ``report.html``.

    Raises:
        StudyError: a bad format, an unreadable results file (:class:`ResultsError`) or an
            output directory that cannot be written.
    """
    return write_figures_and_page(results, out_dir, fmt, processes=processes)[0]


_save_figures = save_figures  # the name tests and older callers use
