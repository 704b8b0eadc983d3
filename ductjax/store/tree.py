"""A group of a results file read back as the nested dict its writer was given
(:func:`ductjax.store.schema.write_tree_file`): ``"attrs"`` holding the attributes as plain
Python and NumPy values (text as ``str``), each dataset as a NumPy array, each subgroup as such
a dict. h5py and NumPy only, so that ``ductjax info`` reads with them alone."""

from __future__ import annotations

from typing import Any

import h5py
import numpy as np

__all__ = ["plain_attrs", "read_tree"]


def plain_attrs(obj: Any) -> dict[str, Any]:
    """The attributes of an HDF5 object: NumPy scalars as Python values, text arrays as
    arrays of ``str``."""
    return {k: _plain_attr(v) for k, v in obj.attrs.items()}


def _plain_attr(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray) and v.dtype.kind in "SO":
        return np.array([x.decode() if isinstance(x, bytes) else x for x in v])
    return v


def read_tree(g: h5py.Group, *, datasets: bool = True) -> dict[str, Any]:
    """The group ``g`` as a nested dict (see the module's docstring); without ``datasets``,
    its attributes and subgroups only (what the verdict table reads)."""
    out: dict[str, Any] = {"attrs": plain_attrs(g)}
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            out[k] = read_tree(v, datasets=datasets)
        elif datasets:
            data = v[()]
            if v.dtype.kind in "SO":
                data = np.array([x.decode() if isinstance(x, bytes) else x for x in data])
            out[k] = data
    return out
