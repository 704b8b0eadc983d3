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
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from typing import IO, Any

__all__ = ["Progress", "add_quiet_argument", "silent"]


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

    # -- phases ----------------------------------------------------------------------------

    def phase(self, name: str, total: int | None, unit: str = "step", *, done: int = 0) -> None:
        """Start phase ``name`` of ``total`` ``unit``s (None: unknown), ``done`` of them
        already done (a resumed phase); the phase before it ends."""
        self.end()
        self.name, self.total, self.unit = name, total, unit
        self.done = self.start_done = done
        self.t0 = self._last_line = self.clock()
        self._shown = False
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total,
                initial=done,
                unit=unit,
                file=self.stream,
                desc=f"{self.command}: {name}",
                dynamic_ncols=True,
            )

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
