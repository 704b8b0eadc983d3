"""The one way a file of the project is replaced (:func:`replacing`), and the clean-up of
the temporaries a killed writer leaves (:func:`remove_stale_temporaries`).

A bottom-layer utility (docs/architecture.md): it imports no ductjax module, so the results
file (:mod:`ductjax.store`), the compilation cache (:mod:`ductjax.cache`), the analysis
journals and the report all replace their files through it.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
from collections.abc import Iterator
from pathlib import Path

__all__ = ["replacing", "remove_stale_temporaries"]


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
