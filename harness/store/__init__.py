"""What a run leaves behind: MLflow tracking, weights-only checkpoints, run locks and provenance tags.

Infrastructure only: nothing here imports the config, the suites, training or studies."""
