"""The figures layer (docs/architecture.md): matplotlib figures (``plots``), one registered
view per results group (``views``) and the HTML report (``report``), all drawn from a results
file only."""
