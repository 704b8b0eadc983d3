"""The one way a file of the project is replaced (:func:`replacing`), and the clean-up of
the temporaries a killed writer leaves (:func:`remove_stale_temporaries`), and the writer's
lock of a study (:func:`writer_lock`, docs/model.md §10, "Who may replace what").

A bottom-layer utility (docs/architecture.md): it imports no ductjax module, so the results
file (:mod:`ductjax.store`), the compilation cache (:mod:`ductjax.base.cache`), the analysis
journals and the report all replace their files through it.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import os
import re
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LockError", "replacing", "remove_stale_temporaries", "writer_lock"]


class LockError(Exception):
    """A writer's lock that cannot be taken: held by another live process, or its folder
    cannot be made or written. The message is one line and names the file."""


@contextlib.contextmanager
def replacing(path: str | os.PathLike, tag: str = "") -> Iterator[Path]:
    """The one way a file of the project is replaced: write the yielded temporary
    ``<path>.tmp-<pid>[<tag>]``; on success it is fsync'ed and renamed onto ``path``, and the
    folder is fsync'ed, so that ``path`` is at every moment (and after a power cut) the old
    file or the new one. Whatever fails, no temporary is left. ``tag`` tells apart the
    temporaries of threads of one process that replace the same file."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}{tag}")
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


_TMP_RE = re.compile(r"\.tmp-(\d+)$")


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the ``<path>.tmp-<pid>`` files left by killed writers (their pid is gone).

    A writer's temporary is only ever renamed onto ``path`` or removed by that writer, so one
    whose process no longer exists can never become a results file. Returns what was removed.
    """
    path = Path(path)
    removed = []
    for p in path.parent.glob(f"{glob.escape(path.name)}.tmp-*"):
        m = _TMP_RE.search(p.name)
        if m and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1))):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _os_error(path: Path, exc: OSError) -> LockError:
    """The machine's refusal (read-only, not a folder, no space, ...) as a one-line error."""
    where = exc.filename if exc.filename is not None else path
    return LockError(f"{where}: cannot write {path}: {exc.strerror or exc}")


#: The results files whose writer lock this process holds: the lock is re-entrant, so a
#: command that holds it for its whole run can still write its group (store.write_group).
_HELD: set[str] = set()


@contextlib.contextmanager
def writer_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive writer's lock of the study whose results file is ``out``.

    One lock covers ``out`` and ``<out>.partial/``: every command that writes a results file
    holds it from before it computes until the file is written (run, simulate, and the
    analysis commands through :func:`ductjax.store.analysis`), and
    :func:`ductjax.store.write_group` takes it while it writes. The lock is an
    ``fcntl.flock`` on ``<out>.lock``, which holds the owner's pid; the kernel drops it when
    its process dies however it dies, so a lock file left by a killed process is simply
    taken over. Taking the lock also proves ``out``'s folder writable, and
    clears the temporaries of dead writers. The lock file is removed on release.

    Raises:
        LockError: another live process holds the lock ("in use by process N"), or the
            folder cannot be made or written (read-only, under /proc, a file in the way).
    """
    out = Path(out)
    key = os.path.abspath(out)
    if key in _HELD:  # this process holds it already (a command writing a group of its file)
        yield out
        return
    lock = out.with_name(out.name + ".lock")
    while True:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise _os_error(out, exc) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise LockError(
                f"{out}: in use by process {owner} (another ductjax command is writing this "
                f"study); wait for it to finish, or give another --out"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise _os_error(out, exc) from exc
        # The previous owner may have removed the lock file between our open and our flock:
        # then we hold a lock on a file nobody else can see, so try again on the new one.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        remove_stale_temporaries(out)
        _HELD.add(key)
        yield out
    finally:
        _HELD.discard(key)
        # Unlink before unlocking, so a waiter that opened the old file sees the mismatch.
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)
