"""JAX's persistent compilation cache for the ``ductjax`` command (docs/performance.md).

Where the compiled programs are kept:

- ``$DUCTJAX_CACHE_DIR`` when it is set (``none`` turns the cache off);
- otherwise ``$XDG_CACHE_HOME/ductjax``, by default ``~/.cache/ductjax``.

The command line turns the cache on when a command starts (:func:`enable`); importing the
library changes nothing in its caller's JAX configuration. A cache entry is keyed by the
program, the jaxlib version, the XLA flags and the device assignment, and holds the machine
code XLA produced for that key, so a hit runs the very code a compile would have given (the
same bits). An entry JAX cannot read (truncated, corrupt) is reported as a warning and the
program is compiled again.
"""

from __future__ import annotations

import hashlib
import os
import threading
from pathlib import Path

from ductjax.base.atomic import replacing

__all__ = ["ENV", "active", "cache_dir", "enable", "load_bytes", "save_bytes", "key_of"]

ENV = "DUCTJAX_CACHE_DIR"


def cache_dir() -> Path | None:
    """The cache folder the environment asks for, or None when ``$DUCTJAX_CACHE_DIR`` is
    ``none``."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() == "none":
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:  # no home folder to be found: no cache
            return None
    return Path(base).expanduser() / "ductjax"


def enable() -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir` and cache every program,
    however small or quick to compile (the default thresholds would skip the small ones,
    which together cost about a second per study). Returns the folder, or None when off or
    when the folder cannot be made (then a warning says so, and every program is compiled,
    as without a cache); either turns off a cache an earlier call in this process turned
    on."""
    import jax

    path = cache_dir()
    if path is None:
        _off(jax)
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        # Said once, so that a mistyped DUCTJAX_CACHE_DIR is not a silent minute per run.
        import warnings

        reason = exc.strerror or type(exc).__name__
        warnings.warn(
            f"compilation cache off: cannot use {path} as its folder ({reason}); set "
            f"DUCTJAX_CACHE_DIR to a folder, or to none",
            RuntimeWarning,
            stacklevel=2,
        )
        _off(jax)
        return None
    if jax.config.jax_compilation_cache_dir not in (None, str(path)):
        _reset()
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


def _reset() -> None:
    # JAX opens its cache folder once per process and keeps it: a new folder (or none) alone
    # would go unheeded, the programs kept in the old one and the executable store moved.
    from jax.experimental.compilation_cache import compilation_cache

    compilation_cache.reset_cache()


def _off(jax) -> None:
    """Turn off a cache an earlier :func:`enable` of this process turned on."""
    if jax.config.jax_compilation_cache_dir is not None:
        _reset()
        jax.config.update("jax_compilation_cache_dir", None)


def active() -> bool:
    """Whether the cache is on in this process (:func:`enable`, or the caller's own JAX
    configuration)."""
    return _folder() is not None


def _folder() -> Path | None:
    """The folder JAX's persistent cache uses, if it is on (set by :func:`enable`, or by the
    caller's own JAX configuration)."""
    import jax

    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) if folder else None


def key_of(*parts: str) -> str:
    """A file-name-safe key of ``parts`` and of everything else that changes machine code:
    the JAX and jaxlib versions, the XLA flags, the platform and the CPU's features."""
    import jax
    import jaxlib

    h = hashlib.sha256()
    cpu = ""
    try:
        cpu = next(
            (ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")),
            "",
        )
    except OSError:
        pass
    dev = jax.devices()[0]
    for p in (
        jax.__version__,
        jaxlib.__version__,
        os.environ.get("XLA_FLAGS", ""),
        dev.platform,
        getattr(dev.client, "platform_version", ""),
        cpu,
        *parts,
    ):
        h.update(p.encode())
        h.update(b"\0")
    return h.hexdigest()


def load_bytes(name: str) -> bytes | None:
    """The payload saved as ``name``, or None when the cache is off, there is none, or it
    does not match its checksum (a truncated or corrupt file is ignored, and overwritten by
    the next :func:`save_bytes`)."""
    folder = _folder()
    if folder is None:
        return None
    try:
        data = (folder / name).read_bytes()
    except OSError:
        return None
    digest, payload = data[:32], data[32:]
    return payload if len(data) > 32 and hashlib.sha256(payload).digest() == digest else None


def save_bytes(name: str, payload: bytes) -> None:
    """Save ``payload`` as ``name`` with its checksum, atomically (a reader sees the old file
    or the new one, never half of one); silently nothing when the cache is off or read-only."""
    folder = _folder()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # One temporary per thread: the devices' threads may save the same program at once.
        with replacing(folder / name, f"-{threading.get_ident()}") as tmp:
            tmp.write_bytes(hashlib.sha256(payload).digest() + payload)
    except OSError:
        pass
