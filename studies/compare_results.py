"""Compare two results files bit for bit: every dataset and every attribute.

    python studies/compare_results.py OLD.h5 NEW.h5 [--only metrics,samples,...]
        [--ignore created,wall_time_s,...] [--rtol 1e-9]

Prints one line per difference (a dataset or attribute present in one file only, or with
other bits) and a count per top-level group; exits 1 if anything differs. This is how a
refactor shows that it changed no result: regenerate a committed study with the new code
and compare it with the committed file. Timing and provenance attributes (``created``,
``wall_time_s``, ``seconds``, ``ductjax_version``, ``jax_version``, ...) differ between any
two runs and are ignored by default.

With ``--rtol R`` a float dataset or attribute passes when every element is within R
relative of the old one (|new - old| <= R |old|, NaN where the old has NaN); integers, strings
and shapes must still be equal. A change of numerics (docs/performance.md) is checked so; each
float item that is not bitwise equal prints its largest relative difference.
"""

from __future__ import annotations

import argparse
import sys

import h5py
import numpy as np

#: attributes that record when and how long, not what
DEFAULT_IGNORE = ("created", "wall_time_s", "seconds", "ductjax_version", "jax_version", "devices")


def _items(path: str, only: set[str] | None, ignore: set[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    with h5py.File(path, "r") as f:

        def keep(name: str) -> bool:
            return only is None or name.split("/")[0] in only

        for k, v in f.attrs.items():
            if k not in ignore and (only is None or "/" in only):
                out[f"/@{k}"] = v

        def visit(name: str, obj: object) -> None:
            if not keep(name):
                return
            if isinstance(obj, h5py.Dataset):
                out[f"/{name}"] = obj[()]
            for k, v in obj.attrs.items():
                if k not in ignore:
                    out[f"/{name}@{k}"] = v

        f.visititems(visit)
    return out


def _rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |b - a| / |a| over the elements (inf where NaN-ness differs)."""
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if np.any(nan_a != nan_b):
        return float("inf")
    a, b = a[~nan_a].astype(np.float64), b[~nan_b].astype(np.float64)
    if a.size == 0:
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(a == b, 0.0, np.abs(b - a) / np.abs(a))
    return float(np.max(r))


def _same(a: object, b: object, rtol: float | None = None) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
        return False
    if a.dtype.kind == "f":
        # bitwise: NaN equals NaN of the same bits, -0.0 differs from 0.0
        if a.tobytes() == b.tobytes():
            return True
        return rtol is not None and _rel_diff(a, b) <= rtol
    return bool(np.array_equal(a, b))


def _how(a: object, b: object) -> str:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape == b.shape and a.dtype.kind == b.dtype.kind == "f":
        return f" (largest relative difference {_rel_diff(a, b):.2e})"
    return ""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old")
    p.add_argument("new")
    p.add_argument("--only", help="comma-separated top-level groups to compare ('/' = root)")
    p.add_argument("--ignore", default=",".join(DEFAULT_IGNORE), help="attributes to skip")
    p.add_argument("--rtol", type=float, help="float items may differ by this much, relative")
    args = p.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None
    ignore = set(filter(None, args.ignore.split(",")))
    a, b = _items(args.old, only, ignore), _items(args.new, only, ignore)
    bad: dict[str, int] = {}
    total: dict[str, int] = {}
    for k in sorted(set(a) | set(b)):
        group = k[1:].split("/")[0].split("@")[0] or "/"
        total[group] = total.get(group, 0) + 1
        if k not in a or k not in b:
            print(f"{k}: only in {'new' if k not in a else 'old'}")
        elif not _same(a[k], b[k], args.rtol):
            print(f"{k}: differs{_how(a[k], b[k])}")
        else:
            if args.rtol is not None and not _same(a[k], b[k]):
                print(f"{k}: within rtol{_how(a[k], b[k])}")
            continue
        bad[group] = bad.get(group, 0) + 1
    for g in sorted(total):
        print(
            f"{g}: {total[g] - bad.get(g, 0)} of {total[g]} datasets and attributes "
            + ("bitwise equal" if args.rtol is None else f"equal within rtol {args.rtol:g}")
        )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
