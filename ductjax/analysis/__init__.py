"""The analysis layer (docs/architecture.md): computations over the engine that return data
and write nothing but their journal: the Monte Carlo study (``study``: ``run_study``,
``simulate``), gain sensitivity, tuning, global sensitivity, the worst case and the margin,
rare events and the engine benchmark. The commands write their results groups."""
