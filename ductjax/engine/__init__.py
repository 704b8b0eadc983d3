"""The engine layer (docs/architecture.md): a study turned into the pytrees the engine
computes with (``montecarlo.prepare``), the batched forward (``montecarlo``) and gradient (``autodiff``)
engines, each compiled program kept once per process (``programs``), the draws (``qmc``), the
devices (``distributed``), the memory budget and the requirement verdicts. ``_peers`` holds the
independent NumPy, scipy and numba implementations the tests and ``ductjax bench`` compare with."""
