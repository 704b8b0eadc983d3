"""The journal of an analysis in progress: :class:`Journal`, which lives in
:mod:`ductjax.store.journal` with the rest of the results file's I/O; the analyses import it
from here."""

from ductjax.store.journal import Journal

__all__ = ["Journal"]
