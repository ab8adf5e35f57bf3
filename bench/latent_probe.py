"""Does a run's latent carry the task? Read from results files alone (plus the suite's task list).

For each results file: the posterior means z of its last evaluation (``latents``, one per evaluated train and
test task), the task each belongs to, and that task's hidden parameter (ML1: the goal position after reset;
MuJoCo and the toys: ``Task.params``). Prints

- the spread of z across tasks against the prior's unit spread and against the run's own posterior σ
  (``train/posterior_std_mean``): a z that does not move between tasks carries nothing;
- the leave-one-out R² of a ridge regression from z to the task parameter (1: z determines the parameter,
  <= 0: no better than the mean);
- the adaptation gain of the last evaluation (scored − first episode's return, train and test) and the test
  success or return.

    python bench/latent_probe.py results/small/reach/pearl/seed0.json results/small/reach/metacard/seed0.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harness.suites import ML1_TASKS, make_suite  # noqa: E402
from harness.suites.base import SuiteOptions, TaskSuite  # noqa: E402
from metacard.core.config import with_overrides  # noqa: E402

RIDGE = 1e-3
"""Ridge penalty on standardised z: keeps a 20-point fit of 5-10 latent dims from interpolating noise."""


def task_parameters(suite: TaskSuite, env: str, split: str, index: np.ndarray) -> np.ndarray:
    """[N, P] hidden parameter of each evaluated task: the ML1 goal after reset, else ``Task.params``."""
    tasks = suite.train_tasks if split == "train" else suite.test_tasks
    if env not in ML1_TASKS:
        return np.asarray([[v for _, v in tasks[i].params] for i in index], dtype=np.float64)
    one = suite.make_env()
    goals = []
    for i in index:
        one.set_task(tasks[i])
        one.reset(0)
        goals.append(one.goal)
    one.close()
    return np.asarray(goals)


def loo_r2(z: np.ndarray, y: np.ndarray) -> float:
    """Leave-one-out R² of ridge regression y ~ z (both [N, *]), averaged over y's varying columns."""
    n = len(z)
    zs = (z - z.mean(0)) / np.maximum(z.std(0), 1e-8)
    keep = y.std(0) > 1e-9
    y = y[:, keep]
    if n < 6 or not keep.any():
        return float("nan")
    pred = np.empty_like(y)
    for i in range(n):
        mask = np.arange(n) != i
        x = np.c_[np.ones(mask.sum()), zs[mask]]
        w = np.linalg.solve(x.T @ x + RIDGE * np.eye(x.shape[1]), x.T @ y[mask])
        pred[i] = np.r_[1.0, zs[i]] @ w
    ss_res = ((y - pred) ** 2).sum(0)
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)
    return float(np.mean(1 - ss_res / ss_tot))


def probe(path: Path) -> dict[str, object]:
    record = json.loads(path.read_text(encoding="utf-8"))
    latents = record.get("latents")
    metrics = record["evaluations"]["metrics"]

    def last(key: str) -> float:
        values = [v for v in metrics.get(key, []) if v is not None]
        return values[-1] if values else float("nan")

    out: dict[str, object] = {"file": str(path), "method": record["method"], "env": record["env"]}
    for split in ("train", "test"):
        out[f"gain_{split}"] = last(f"eval/{split}/return") - last(f"eval/{split}/return_episode_1")
    out["test_score"] = (
        last("eval/test/success_rate") if "eval/test/success_rate" in metrics else last("eval/test/return")
    )
    out["posterior_std"] = last("train/posterior_std_mean")
    if not latents or not latents["z"] or not latents["z"][0]:
        return {**out, "z_spread": float("nan"), "r2": float("nan")}
    z = np.asarray(latents["z"], dtype=np.float64)
    split = np.asarray(latents["split"])
    index = np.asarray(latents["task_index"])
    options = with_overrides(SuiteOptions(), {k: v for k, v in record["config"]["suite"].items()})
    suite = make_suite(record["env"], int(record["seed"]), options)
    y = np.concatenate([task_parameters(suite, record["env"], s, index[split == s]) for s in ("train", "test")])
    z = np.concatenate([z[split == s] for s in ("train", "test")])
    out["z_spread"] = float(z.std(0).mean())
    out["r2"] = loo_r2(z, y)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    args = parser.parse_args()
    print("| run | test score | gain train | gain test | z spread | posterior σ | LOO R² (z → task) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for path in args.files:
        p = probe(path)
        print(
            f"| {p['method']} {p['env']} | {p['test_score']:.2f} | {p['gain_train']:+.2f} | {p['gain_test']:+.2f} |"
            f" {p['z_spread']:.3f} | {p['posterior_std']:.3f} | {p['r2']:.2f} |"
        )


if __name__ == "__main__":
    main()
