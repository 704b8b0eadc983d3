"""``ductjax info FILE.h5``: what a results file holds (:mod:`ductjax.store.info`, read with
h5py alone: no JAX, well under a second)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def main(args: argparse.Namespace) -> int:
    path: Path = args.file
    if not path.is_file():
        print(f"ductjax: error: {path}: no such results file", file=sys.stderr)
        return 2
    from ductjax.store.info import describe

    try:
        text = describe(path)
    except OSError:
        print(f"ductjax: error: {path}: not an HDF5 file", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"ductjax: error: {exc}", file=sys.stderr)
        return 2
    print(text)
    return 0
