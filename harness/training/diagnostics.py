"""Run diagnostics that make a stuck run visible (docs/metrics.md, "Diagnostics").

Pure functions over collected data: the discounted return of the replayed data (the number
a critic's mean Q should be near), the per-episode reduction of the step diagnostics a suite
reports (Meta-World's ``obj_to_target`` …) and the policy's distance from the uniform one. The hints read
from them at the end of a run are `reports.hints`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

EPISODE_REDUCTIONS: Mapping[str, str] = {
    "obj_to_target": "min",  # Meta-World: distance of the object (or handle) to its goal, metres
    "near_object": "max",  # Meta-World: the gripper reached the object at some step (0/1)
    "grasp_success": "max",  # Meta-World: a grasp held at some step (0/1)
}
"""How each step diagnostic a suite reports in ``StepResult.diagnostics`` is reduced over an episode."""


def reduce_episode(values: Mapping[str, list[float]]) -> dict[str, float]:
    """Per-episode reduction of step diagnostics: ``{"min_obj_to_target": …, "max_near_object": …}``."""
    out = {}
    for name, series in values.items():
        how = EPISODE_REDUCTIONS.get(name, "mean")
        out[f"{how}_{name}"] = float(getattr(np, how)(series))
    return out


def returns_to_go(rew: np.ndarray, episode_lengths: Sequence[int], discount: float) -> np.ndarray:
    """Discounted return from every step to its episode's end, G_t = Σ_{k≥0} γ^k r_{t+k}: [n].

    ``rew`` holds whole episodes back to back ([n], n = Σ lengths). Truncated episodes are not
    bootstrapped, so near a time limit G_t is below the value a critic should predict.
    """
    rew = np.asarray(rew, np.float64).reshape(-1)
    if sum(episode_lengths) != rew.shape[0]:
        raise ValueError(f"episode lengths sum to {sum(episode_lengths)}, rewards have {rew.shape[0]}")
    out = np.empty_like(rew)
    end = rew.shape[0]
    for length in reversed(episode_lengths):
        g = 0.0
        for t in range(end - 1, end - length - 1, -1):
            g = rew[t] + discount * g
            out[t] = g
        end -= length
    return out


class ReplayReturn:
    """Mean discounted scaled return-to-go of the RL buffer, weighted as the buffer is sampled.

    Batches draw tasks uniformly, then transitions uniformly within a task, so the mean is the
    average over tasks of each task's mean. Ring-buffer eviction is ignored (a small budget
    never fills its buffers).
    """

    def __init__(self, num_tasks: int, reward_scale: float, discount: float) -> None:
        self.reward_scale, self.discount = reward_scale, discount
        self.sums = np.zeros(num_tasks)
        self.counts = np.zeros(num_tasks, np.int64)

    def add(self, task_id: int, rew: np.ndarray, episode_lengths: Sequence[int]) -> None:
        g = returns_to_go(self.reward_scale * np.asarray(rew), episode_lengths, self.discount)
        self.sums[task_id] += g.sum()
        self.counts[task_id] += g.shape[0]

    def mean(self) -> float:
        seen = self.counts > 0
        return float((self.sums[seen] / self.counts[seen]).mean()) if seen.any() else float("nan")

    def state_dict(self) -> dict[str, Any]:
        return {"sums": self.sums.tolist(), "counts": self.counts.tolist()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.sums = np.asarray(state["sums"], np.float64)
        self.counts = np.asarray(state["counts"], np.int64)


def log_pi_above_uniform(log_pi_mean: float, num_actions: int) -> float:
    """Mean log π minus the log density of the uniform policy on [-1, 1]^|A| (−|A| log 2): 0 = uniform."""
    return log_pi_mean + num_actions * float(np.log(2.0))
