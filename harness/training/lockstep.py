"""What every training loop of K seeds in lockstep shares (docs/seeds.md): one agent for all seeds, one
iteration count, and per-seed state (`harness.training.offpolicy.SeedRun`,
`harness.training.onpolicy.OnPolicySeed`) that checkpoints as K separate states, each exactly what that seed
run alone would save."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from harness.config.run_config import RunConfig
from harness.suites.base import TaskSuite
from harness.training.protocol import EvalResult, eval_tasks, evaluate_seed_splits
from harness.training.vec_env import VecMetaEnv
from metacard.core.seeds import merge_states, split_state

# env slots per seed at least (all train tasks where fewer): off-policy iteration 0 collects every train task this many
# at a time, a harness choice (oyster's rlkit/core/rl_algorithm.py collects them one task at a time)
MIN_SLOTS = 10


class SeedState(Protocol):
    suite: TaskSuite
    rngs: dict[str, Any]
    generators: dict[str, Any]

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Lockstep:
    """Base of the loops: ``agent`` (K seeds), ``seeds`` (one `SeedState` each, in the agent's order), ``iteration``,
    ``cfg`` (the first seed's; the protocol is every seed's) and ``vec`` (K groups of slots, seed-major)."""

    agent: Any
    seeds: Sequence[SeedState]
    iteration: int
    cfg: RunConfig
    vec: VecMetaEnv

    @property
    def num_seeds(self) -> int:
        return len(self.seeds)

    def eval_tasks(self, suite: TaskSuite, split: str) -> list:
        return eval_tasks(suite.train_tasks, suite.test_tasks, self.cfg.protocol, split)

    def evaluate(self) -> list[dict[str, EvalResult]]:
        """The meta-test of every seed on its own suite with its own streams, all slots in one rollout."""
        return evaluate_seed_splits(
            self.agent,
            self.vec,
            [s.suite for s in self.seeds],
            self.cfg.protocol,
            [s.rngs["eval"] for s in self.seeds],
            [s.generators["eval_act"] for s in self.seeds],
        )

    def state_dicts(self) -> list[dict[str, Any]]:
        """One state per seed, each exactly what that seed run alone would checkpoint."""
        agent = self.agent.state_dict()
        return [
            {"iteration": self.iteration, "agent": split_state(agent, k, self.num_seeds), **s.state_dict()}
            for k, s in enumerate(self.seeds)
        ]

    def load_state_dicts(self, states: Sequence[dict[str, Any]]) -> None:
        iterations = {int(st["iteration"]) for st in states}
        if len(iterations) != 1:
            raise ValueError(
                f"seeds checkpointed at different iterations ({sorted(iterations)}) cannot resume together"
            )
        self.iteration = iterations.pop()
        self.agent.load_state_dict(merge_states([st["agent"] for st in states]))
        for s, st in zip(self.seeds, states, strict=True):
            s.load_state_dict(st)
