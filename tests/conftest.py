"""Test-wide settings: one torch thread, deterministic kernels, and a migrated MLflow store template."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)
# system metrics off (tests compare whole metric histories; a run past 10 s would add system/* points);
# tests/test_cli_mlflow.py switches them on where it checks them
os.environ.setdefault("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "false")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Learning tests first (stable, so each keeps its order): with ``-n 2`` the few multi-minute tests start
    at once and the short ones fill in behind them, instead of one long test starting last on one worker while
    the other idles (longest-first scheduling). Every worker sorts the same collection the same way."""
    items.sort(key=lambda item: item.get_closest_marker("learning") is None)


@pytest.fixture(scope="session")
def _mlflow_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mlflow.tracking import MlflowClient

    path = tmp_path_factory.mktemp("mlflow-template") / "mlflow.db"
    MlflowClient(f"sqlite:///{path}").search_experiments()  # runs the Alembic migrations once (~1.6 s)
    return path


@pytest.fixture
def mlflow_uri(tmp_path: Path, _mlflow_template: Path) -> str:
    """A fresh, real SQLite MLflow store for this test."""
    db = tmp_path / "mlflow.db"
    shutil.copy(_mlflow_template, db)
    return f"sqlite:///{db}"
