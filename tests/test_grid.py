"""Grid expansion (pure) and the local executor's isolation of failing and dying jobs."""

from __future__ import annotations

import multiprocessing
import os
from pathlib import Path

import pytest

from harness.studies.executors import LocalExecutor, absolute_tracking_uri, make_executor
from harness.studies.grid import expand


def test_expand_orders_methods_then_envs_then_seeds_then_variants() -> None:
    cells = expand(["metacard"], ["point-robot", "point-robot-wind"], [0, 1, 2], variants=["default", "no-lcard"])
    assert len(cells) == 1 * 2 * 3 * 2
    assert [(c.env, c.seed, c.variant) for c in cells[:4]] == [
        ("point-robot", 0, "default"),
        ("point-robot", 0, "no-lcard"),
        ("point-robot", 1, "default"),
        ("point-robot", 1, "no-lcard"),
    ]
    assert [c.env for c in cells[6:]] == ["point-robot-wind"] * 6
    assert len({c.config.config_hash for c in cells}) == len(cells)
    assert cells[1].name == "metacard[no-lcard] point-robot s0" and cells[0].name == "metacard point-robot s0"
    # the variant reaches the config (beta = 0 is the Fig. 7 ablation), the seed too
    assert cells[0].config.algo != cells[1].config.algo
    assert [c.config.seed for c in cells[:6:2]] == [0, 1, 2]


def test_expand_is_pure_and_deterministic() -> None:
    first = expand(["pearl"], ["point-robot"], [0, 1])
    assert [c.config.config_hash for c in first] == [
        c.config.config_hash for c in expand(["pearl"], ["point-robot"], [0, 1])
    ]


def test_expand_applies_overrides_and_budget_to_every_cell() -> None:
    cells = expand(
        ["pearl", "metacard"], ["point-robot"], [0], budget="small", overrides={"schedule.num_iterations": "3"}
    )
    assert [c.method for c in cells] == ["pearl", "metacard"]
    assert all(c.config.schedule.num_iterations == 3 and c.config.budget == "small" for c in cells)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"methods": ["pearl"], "variants": ["no-lcard"]}, "unknown variant 'no-lcard' for pearl"),
        ({"methods": ["nope"]}, "unknown method 'nope'"),
        ({"envs": ["door-open"]}, "unknown env 'door-open'"),
        ({"seeds": [0, 0]}, "duplicate seed in the grid: 0"),
        ({"seeds": []}, "at least one seed"),
        ({"overrides": {"schedule.nope": 1}}, "unknown config key 'schedule.nope'"),
    ],
)
def test_expand_rejects_bad_grids_with_one_line(kwargs: dict, message: str) -> None:
    args = {"methods": ["pearl"], "envs": ["point-robot"], "seeds": [0]} | kwargs
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        expand(args.pop("methods"), args.pop("envs"), args.pop("seeds"), **args)


def test_tracking_uri_is_made_absolute_for_workers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert absolute_tracking_uri("sqlite:///store/mlflow.db") == f"sqlite:///{tmp_path}/store/mlflow.db"
    assert absolute_tracking_uri(f"sqlite:///{tmp_path}/m.db") == f"sqlite:///{tmp_path}/m.db"
    assert absolute_tracking_uri("http://10.0.0.1:5000") == "http://10.0.0.1:5000"
    for bad in ("mlflow.db", "file:./mlruns", "sqlite://"):
        with pytest.raises(ValueError, match="cannot be shared by workers"):
            absolute_tracking_uri(bad)


def test_workers_and_scheduler_exclude_each_other() -> None:
    with pytest.raises(ValueError, match="exclude each other"):
        make_executor(workers=2, scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="--workers must be >= 1"):
        make_executor(workers=0)


def _job(x: object) -> object:
    """A job for spawned workers (importable by name): doubles, raises, or kills its process."""
    if x == "raise":
        raise RuntimeError("bad cell\nsecond line")
    if x == "die":
        os._exit(3)
    return 2 * x  # type: ignore[operator]


def test_local_executor_isolates_a_raising_and_a_dying_job() -> None:
    items = [1, "raise", "die", 4, 5]
    seen: list[int] = []
    out = LocalExecutor(workers=2).map(_job, items, [str(i) for i in items], lambda i, _: seen.append(i))
    assert [o.name for o in out] == ["1", "raise", "die", "4", "5"]
    assert [o.value for o in out if o.ok] == [2, 8, 10]
    assert out[1].error == "RuntimeError: bad cell" and "Traceback" in (out[1].traceback or "")
    assert out[2].error == "worker process died (exit code 3)"
    assert sorted(seen) == list(range(len(items)))


@pytest.mark.timeout(120)
def test_a_raising_progress_callback_loses_no_job_and_leaves_no_worker_behind() -> None:
    seen: list[int] = []

    def on_done(index: int, _: object) -> None:
        seen.append(index)
        if len(seen) == 1:
            raise BrokenPipeError("progress line to a closed pipe")

    with pytest.raises(BrokenPipeError, match="closed pipe"):
        LocalExecutor(workers=2).map(_job, [1, 2, 3, 4], ["1", "2", "3", "4"], on_done)
    assert sorted(seen) == [0, 1, 2, 3]  # every job ran to its end and was reported
    assert multiprocessing.active_children() == []
