"""Entry point of ``python -m reports``."""

import os
import sys

from reports.cli import main

# Process-wide MLflow settings, set here rather than in ``main`` so in-process callers keep theirs:
# MLflow retries an unreachable server for minutes by default (a report should fail fast),
# and its download progress bars would clutter stderr, which is for the one error line.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
sys.exit(main())
