"""Tables and figures rebuilt from tracked results alone.

Data flow: an MLflow store -> ``collect`` (tidy frames) -> ``stats`` (means, standard
errors, IQM, bootstrap intervals, probability of improvement) -> ``tables`` / ``plots``
/ ``tsne`` -> files written by ``pipeline`` (also ``python -m reports``).

This package imports no method or harness code: only numpy, pandas, scipy, scikit-learn,
matplotlib and mlflow, so a table can be rebuilt on a laptop from a cluster's store.
"""
