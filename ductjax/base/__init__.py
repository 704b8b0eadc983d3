"""The bottom layer (docs/architecture.md): utilities every other layer may use, none of which
imports another ductjax layer: the atomic file replace and the writer lock (``atomic``), the
executable store (``cache``), JAX's configuration (``jaxsetup``), progress output
(``progress``) and the exact intervals (``stats``)."""
