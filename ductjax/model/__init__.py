"""The model layer (docs/architecture.md, docs/model.md §1-7): one trajectory as pure
functions over frozen pytrees, and the facts it is built from: the study parameters
(``params``), the distributions of ``[uncertainty]``, the plant, the paths, the controllers,
the metrics and the signals, the requirement formulas (``stl``) and the rollout; and the
study file that declares them (``config``: TOML to a validated, frozen ``StudyConfig``), which
no other part of the model reads. Nothing here
batches, compiles or reads a file; importing it imports no module of the layers above."""
