"""Many runs: grids of cells, executors (local processes or Dask), studies with their reports, Optuna tuning.

The top layer: it may import every other part of `harness` (and `reports`, through `studies.report` only);
nothing outside it but the CLI imports it."""
