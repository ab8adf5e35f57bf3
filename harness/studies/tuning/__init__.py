"""``harness tune``'s parts (docs/tuning.md); the driver and the public names are in ``harness/studies/tune.py``.

- ``space.py``: the searched parameters, their parsing, ``TuneSpec`` (what one study optimises) and its validation.
- ``options.py``: ``StudyOptions`` (how to run a study) and ``TuneResult``.
- ``storage.py``: the Optuna storage with heartbeats, sampler, pruner, study creation and retries.
- ``tracking.py``: MLflow bookkeeping (experiment, the study's parent run, tags, child runs).
- ``objective.py``: one trial, its nested harness runs and its intermediate values.
- ``reporting.py``: best parameters, importances, plots on the parent run, preset export.
"""
