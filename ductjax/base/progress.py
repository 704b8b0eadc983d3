"""Progress of a long command, in phases: a tqdm bar on a terminal, plain lines otherwise.

One display for every command that runs longer than a few seconds. A command names its phases
as it enters them (``forward``, ``gradient``, ``fd check``; ``descend``; ...), each with a
total and a unit, and reports steps with whatever it wants the user to watch (the objective,
the best so far)::

    with Progress("tune", quiet=args.quiet) as p:
        p.phase("descend", total=steps, unit="step")
        for k in range(steps):
            ...
            p.update(objective=J, best=best)

On a terminal this is one tqdm bar per phase. Anywhere else (a log file, CI) it is one line
per update, at most one per ``every_s`` seconds, the last of a phase always, and a closing
line per phase::

    [tune] descend 3/40 steps (7.5%), 1.50 steps/s, ETA 25 s, objective 0.0451, best 0.0449
    [tune] descend done: 40 steps in 27 s

The rate and the ETA count only the steps done in this session, so a resumed phase (``done``
> 0) does not claim the earlier work as speed. ``quiet`` shows nothing (``--quiet``).

Compiling is a phase too. A display entered with :meth:`Progress.showing_compiles` shows
every compile that :func:`compiling` announces while it is open (``programs.compile_ahead``
announces its own) as a phase "compiling", with its elapsed time from the first second
(a line at once, then one a second, every 5 s after 10 s), and then goes back to the phase
it interrupted, whose rate leaves the compile out::

    [paper_mc] compiling 2 programs, 0 s
    [paper_mc] compiling 2 programs, 1 s
    [paper_mc] compiling done: 2 programs in 1.3 s
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import IO, Any

__all__ = ["Progress", "add_quiet_argument", "compiling", "silent"]

#: The open displays that show compiles (:meth:`Progress.showing_compiles`), innermost last.
_SHOWING: list[Progress] = []


def add_quiet_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``-q/--quiet`` (no progress display, for scripts) to a command's parser."""
    parser.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="show no progress (for scripts); errors are still reported",
    )


def silent(progress: Progress | None) -> Progress:
    """``progress``, or a display that shows nothing where it is None: the analysis functions
    take an optional display from their command and stay silent without one."""
    return progress if progress is not None else Progress("", quiet=True)


@contextlib.contextmanager
def compiling(n_programs: int) -> Iterator[None]:
    """Around the compiles of ``n_programs`` programs: the innermost open display that shows
    compiles (:meth:`Progress.showing_compiles`) shows them as the phase "compiling"; without
    one, or with no program to compile, nothing is shown."""
    if not _SHOWING or n_programs <= 0:
        yield
        return
    with _SHOWING[-1]._compiling(n_programs):
        yield


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


class Progress:
    """The progress display of one command (see the module docstring).

    Args:
        command: the command's name, the prefix of every line.
        stream: where to write; default stderr. A bar is drawn only if it is a terminal.
        quiet: show nothing at all.
        every_s: in plain lines, the least time [s] between two lines of a phase.
        clock: the time source [s] (for the tests).
    """

    def __init__(
        self,
        command: str,
        *,
        stream: IO[str] | None = None,
        quiet: bool = False,
        every_s: float = 0.0,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self.command, self.quiet, self.every_s, self.clock = command, quiet, every_s, clock
        self.stream = stream if stream is not None else sys.stderr
        self.tty = not quiet and bool(getattr(self.stream, "isatty", lambda: False)())
        self.name: str | None = None
        self._bar = None

    #: Seconds between two lines of the compiling phase: (in its first 10 s, after them).
    compile_ticks_s = (1.0, 5.0)

    # -- phases ----------------------------------------------------------------------------

    def phase(self, name: str, total: int | None, unit: str = "step", *, done: int = 0) -> None:
        """Start phase ``name`` of ``total`` ``unit``s (None: unknown), ``done`` of them
        already done (a resumed phase); the phase before it ends."""
        self.end()
        self.name, self.total, self.unit = name, total, unit
        self.done = self.start_done = done
        self.t0 = self._last_line = self.clock()
        self._shown = False
        self.info = {}
        if self.tty:
            self._open_bar()

    def _open_bar(self) -> None:
        from tqdm import tqdm

        self._bar = tqdm(
            total=self.total,
            initial=self.done,
            unit=self.unit,
            file=self.stream,
            desc=f"{self.command}: {self.name}",
            dynamic_ncols=True,
        )

    # -- compiling -------------------------------------------------------------------------

    @contextlib.contextmanager
    def showing_compiles(self) -> Iterator[Progress]:
        """While open, :func:`compiling` shows its compiles on this display (nothing where
        it is quiet)."""
        _SHOWING.append(self)
        try:
            yield self
        finally:
            _SHOWING.remove(self)

    @contextlib.contextmanager
    def _compiling(self, n: int) -> Iterator[None]:
        """The phase "compiling" of ``n`` programs around the block, between the lines (or in
        the bar) of the phase it interrupts; that phase then goes on, its clock moved on by
        the compile so that its rate counts only its own work."""
        if self.quiet:
            yield
            return
        saved = None
        if self.name is not None:
            if self._bar is not None:  # its bar gives way to the compile's, then comes back
                self._bar.leave = False
                self._bar.close()
                self._bar = None
            saved = dict(vars(self))
            self.name = None
        self.phase("compiling", n, "program")
        t0, stop = self.t0, threading.Event()

        def tick() -> None:
            first, later = self.compile_ticks_s
            while not stop.wait(first if self.clock() - t0 < 10.0 else later):
                if self._bar is not None:
                    self._bar.refresh()
                else:
                    self._compile_line(f", {self.clock() - t0:.0f} s")

        if self._bar is None:
            self._compile_line(", 0 s")
        ticker = threading.Thread(target=tick, name="progress-compiling", daemon=True)
        ticker.start()
        try:
            yield
        finally:
            stop.set()
            ticker.join()
            took = self.clock() - t0
            if self._bar is not None:
                self._bar.update(n)
                self._bar.close()
                self._bar = None
            else:
                self._write(
                    f"[{self.command}] compiling done: {n} {self._units(n)} in {took:.1f} s"
                )
            self.name = None
            if saved is not None:
                vars(self).update(saved)
                self.t0 += took
                self._last_line += took
                if self.tty:
                    self._open_bar()

    def _compile_line(self, elapsed: str) -> None:
        self._write(f"[{self.command}] compiling {self.total} {self._units(self.total)}{elapsed}")

    def update(self, n: int = 1, **info: Any) -> None:
        """``n`` more units of the current phase done; ``info`` (name -> value) is shown
        after the counts, e.g. ``objective=0.045, best=0.044``."""
        if self.name is None:
            if self.quiet:  # the silent display of an analysis function called on its own
                return
            raise RuntimeError("Progress.update before Progress.phase")
        self.done += n
        self.info = info
        if self.quiet:
            return
        if self._bar is not None:
            if info:
                self._bar.set_postfix({k: _fmt(v) for k, v in info.items()}, refresh=False)
            self._bar.update(n)
            return
        now = self.clock()
        last = self.total is not None and self.done >= self.total
        if last or not self._shown or now - self._last_line >= self.every_s:
            self._line(now)

    def end(self) -> None:
        """End the current phase (if any): close its bar, or write its closing line."""
        if self.name is None:
            return
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif not self.quiet:
            took = self.clock() - self.t0
            self._write(
                f"[{self.command}] {self.name} done: {self.done} {self._units(self.done)}"
                f" in {took:.0f} s"
            )
        self.name = None

    def close(self) -> None:
        self.end()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plain lines -----------------------------------------------------------------------

    def _units(self, n: int) -> str:
        """The unit (given in the singular) for ``n`` of them."""
        if n == 1:
            return self.unit
        return self.unit + ("es" if self.unit.endswith(("s", "x", "ch", "sh")) else "s")

    def _line(self, now: float) -> None:
        elapsed = now - self.t0
        rate = (self.done - self.start_done) / elapsed if elapsed > 0 else float("nan")
        parts = [f"[{self.command}] {self.name} {self.done}"]
        if self.total is not None:
            parts[0] += f"/{self.total} {self._units(self.total)}"
            if self.total > 0:
                parts[0] += f" ({100 * self.done / self.total:.1f}%)"
        else:
            parts[0] += f" {self._units(self.done)}"
        parts.append(f"{rate:.2f} {self._units(2)}/s")
        if self.total is not None:
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            parts.append(f"ETA {eta:.0f} s")
        parts += [f"{k} {_fmt(v)}" for k, v in self.info.items()]
        self._write(", ".join(parts))
        self._last_line, self._shown = now, True

    def _write(self, line: str) -> None:
        print(line, file=self.stream, flush=True)
