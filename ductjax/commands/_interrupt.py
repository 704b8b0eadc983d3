"""Ctrl-C ends a command with exit status 130 and one line, whatever the process is doing.

Python raises ``KeyboardInterrupt`` only where the main thread runs Python code: during an
XLA compile (minutes, in C++) it waits, and where it lands in a callback that C++ or the
garbage collector calls, it is printed away or lost (a SIGINT 3 s into a cold
``ductjax worst-case`` was swallowed, and the command ran on to exit 0). And once the
command has unwound, the interpreter's teardown, with XLA threads still compiling, crashed
(``Segmentation fault``, exit 139, in 7 of 8 tries).

So a process that runs a command (:func:`guard`) also has the C-level signal handler
write each signal to a pipe (``signal.set_wakeup_fd``), which a watcher thread reads at
once: if the main thread has not reported the interrupt within :data:`GRACE_S`, the watcher
says the line and leaves with ``os._exit(130)``. The main thread's own report
(:func:`leave`) says the line and leaves the same way, skipping the teardown. Committed work
stays committed: every file is written whole, then renamed (docs/results-format.md).
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading

__all__ = ["GRACE_S", "guard", "leave"]

#: Seconds the main thread has, after a SIGINT, to unwind and report it before the watcher
#: ends the process.
GRACE_S = 3.0

_done = threading.Event()
_message = ["ductjax: interrupted"]


def _say_and_exit() -> None:
    try:
        sys.stdout.flush()
        # a progress bar's line on a terminal ends without a newline
        start = "\n" if sys.stderr.isatty() else ""
    except Exception:  # noqa: BLE001 - a closed stream: still leave
        start = ""
    os.write(2, (start + _message[0] + "\n").encode())
    os._exit(130)


def guard(message: str) -> None:
    """Watch for SIGINT in this process (call once, in the main thread, before the command
    runs): ``message`` is the line said when it ends the command."""
    _message[0] = message
    read, write = socket.socketpair()
    write.setblocking(False)
    try:
        signal.set_wakeup_fd(write.fileno(), warn_on_full_buffer=False)
    except ValueError:  # not the main thread: Python delivers no signal here anyway
        read.close(), write.close()
        return
    keep = (read, write)  # the socket objects must outlive the thread's use of their fds

    def watch() -> None:
        while True:
            data = keep[0].recv(64)
            if not data:
                return
            if signal.SIGINT in data and not _done.wait(GRACE_S):
                _say_and_exit()

    threading.Thread(target=watch, name="ductjax-sigint", daemon=True).start()
    # The main thread leaves at the first bytecode after the signal, without unwinding: the
    # unwinding itself, with XLA threads still compiling or running, crashed (a SIGINT 10-12 s
    # into a cold worst-case or margin: "Segmentation fault" after the line, 4 of 6 tries).
    # Nothing is lost that a SIGKILL would keep: every file is committed whole, the lock is a
    # flock, and the report's drawing processes die with this one (report.draw_in_processes).
    signal.signal(signal.SIGINT, lambda signum, frame: leave())


def leave() -> None:
    """The main thread caught the interrupt: say the line and end the process now, without
    the interpreter's teardown (XLA threads may still be compiling)."""
    _done.set()
    _say_and_exit()
