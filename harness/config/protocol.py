"""How the meta-test runs (exploration, prior and scored episodes, trials, task subsets): a value of every run
config and budget, read by `harness.training.protocol`."""

from __future__ import annotations

from dataclasses import dataclass

from metacard.core.config import check


@dataclass(frozen=True)
class ProtocolConfig:
    num_exploration_episodes: int = 2
    """Episodes collected before the scored ones (oyster MuJoCo: 2; MetaCURE's PEARL on ML1: 3)."""
    num_prior_episodes: int = 2
    """The belief is first inferred after this many episodes (oyster num_exp_traj_eval; 0 = after every episode)."""
    num_scored_episodes: int = 1
    """Episodes after exploration whose return/success is reported (averaged)."""
    num_trials: int = 1
    """Independent repetitions per task (oyster num_evals)."""
    deterministic: bool = True
    """Mean actions at meta-test (oyster eval_deterministic); z stays sampled."""
    max_train_tasks: int | None = 10
    """Evaluate on the first this-many train tasks (None: all)."""
    max_test_tasks: int | None = None
    """Evaluate on the first this-many test tasks (None: all)."""

    def __post_init__(self) -> None:
        check(self.num_exploration_episodes >= 0, "protocol.num_exploration_episodes must be >= 0")
        check(self.num_prior_episodes >= 0, "protocol.num_prior_episodes must be >= 0")
        check(self.num_scored_episodes >= 1, "protocol.num_scored_episodes must be >= 1")
        check(self.num_trials >= 1, "protocol.num_trials must be >= 1")

    @property
    def episodes_per_trial(self) -> int:
        return self.num_exploration_episodes + self.num_scored_episodes
