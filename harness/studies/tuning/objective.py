"""One trial of a study: the (env, seed) harness runs in order, nested under the trial's MLflow run;
with ``StudyOptions.trial_seeds`` the seeds of each env train together (`harness.run.run_seeds`).

Intermediate value ``k`` (reported to the pruner) is the mean over the trial's runs of their latest
evaluation after the trial's ``k``-th evaluation (counted from 0 across its runs in the order they are
logged: run after run, or with ``trial_seeds`` the seeds of an env in turn at each of its iterations),
runs not yet started contributing nothing; the last one equals the objective (docs/tuning.md).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from harness.studies.tuning.options import StudyOptions
from harness.studies.tuning.space import Fixed, TuneSpec
from harness.studies.tuning.storage import requeue
from harness.studies.tuning.tracking import child_runs, create_run, now_ms, open_experiment, set_tags


class Intermediate:
    """Reports intermediate values of one trial (see the module docstring) and prunes."""

    def __init__(self, trial: optuna.Trial, client: MlflowClient, trial_run: str, metric: str) -> None:
        self.trial, self.client, self.trial_run, self.metric = trial, client, trial_run, metric
        self.latest: dict[str, float] = {}
        """The latest evaluation of every started run, by ``ENV/sSEED``."""
        self.batch: list[str] = []
        self.calls = 0
        self.step = 0

    def start(self, keys: list[str]) -> None:
        """The runs trained next, together: their iteration logs arrive one per run and iteration, in this
        order (`harness.training.trainer.Trainer.run_iteration`)."""
        self.batch, self.calls = keys, 0

    def __call__(self, log: Any) -> None:
        key = self.batch[self.calls % len(self.batch)]
        self.calls += 1
        if self.metric not in log.metrics:
            return  # not an evaluation iteration
        self.latest[key] = float(log.metrics[self.metric])
        value = float(np.mean(list(self.latest.values())))
        self.trial.report(value, self.step)
        self.client.log_batch(
            self.trial_run,
            metrics=[
                Metric("objective_intermediate", value, now_ms(), self.step),
                Metric("env_steps", log.env_steps, now_ms(), self.step),
            ],
        )
        self.step += 1
        if self.trial.should_prune():
            raise optuna.TrialPruned(f"intermediate value {value:.4g} at evaluation {self.step - 1}")


def trial_batches(spec: TuneSpec, together: bool) -> list[list[tuple[str, int]]]:
    """The (env, seed) runs of one trial in order, as the groups trained together: one run each, or with
    ``together`` the seeds of each env."""
    runs = [[(env, seed) for seed in spec.seeds] for env in spec.envs]
    return runs if together else [[r] for group in runs for r in group]


class Objective:
    """One trial: the (env, seed) runs in order, each a harness run nested under the trial's MLflow run."""

    def __init__(self, spec: TuneSpec, opts: StudyOptions, tracking_uri: str, parent_id: str, worker: int) -> None:
        self.spec, self.opts, self.uri, self.parent_id, self.worker = spec, opts, tracking_uri, parent_id, worker
        self.client, self.experiment_id = open_experiment(tracking_uri, opts.experiment)

    def __call__(self, trial: optuna.Trial) -> float:
        from harness.run import RunOptions, run_seeds

        params = {n: trial.suggest_float(n, r.low, r.high, log=r.log) for n, r in self.spec.searched.items()}
        common = {
            "optuna_study_name": trial.study.study_name,
            "optuna_trial_number": str(trial.number),
            "method": self.spec.method,  # the study's and each run's tags too: filter any role by method
            "budget": self.spec.budget,
        }
        roles = {"mlflow.parentRunId": self.parent_id, "tune_role": "trial", "kind": "trial", "optuna_state": "RUNNING"}
        trial_run = create_run(self.client, self.experiment_id, f"trial-{trial.number}", {**roles, **common})
        trial.set_user_attr("mlflow_run_id", trial_run)
        trial.set_user_attr("worker", self.worker)
        trial.set_user_attr("trial_seeds", self.opts.trial_seeds)
        fixed = {n: v.value for n, v in self.spec.space.items() if isinstance(v, Fixed)}
        self.client.log_batch(
            trial_run,
            params=[Param(k, repr(v)) for k, v in {**params, **fixed, **self.spec.param_overrides(params)}.items()],
        )
        report = Intermediate(trial, self.client, trial_run, self.spec.metric)
        finals: dict[str, float] = {}
        runs: dict[str, str] = {}
        try:
            with tempfile.TemporaryDirectory(prefix=f"tune-trial{trial.number}-") as ckpt:
                run_opts = RunOptions(
                    self.uri,
                    self.opts.experiment,
                    Path(ckpt),  # fresh runs: a trial never reuses another trial's run or checkpoint
                    fresh=True,
                    progress=self.opts.progress,
                    # kind=trial: same benchmark tags as a study run, so reports must tell them apart
                    tags={"mlflow.parentRunId": trial_run, "tune_role": "run", "kind": "trial", **common},
                    on_iteration=report,
                    device=self.opts.device,
                )
                for batch in trial_batches(self.spec, self.opts.trial_seeds):
                    keys = [f"{env}/s{seed}" for env, seed in batch]
                    report.start(keys)
                    outs = run_seeds([self.spec.config(env, seed, params) for env, seed in batch], run_opts)
                    for key, out in zip(keys, outs, strict=True):
                        if self.spec.metric not in out.metrics:
                            raise RuntimeError(f"run {out.run_id} logged no {self.spec.metric}")
                        finals[key] = float(out.metrics[self.spec.metric])
                        runs[key] = out.run_id
        except optuna.TrialPruned:
            for r in [*child_runs(self.client, trial_run, "FAILED"), self.client.get_run(trial_run)]:
                set_tags(self.client, r.info.run_id, {"pruned": "true", "optuna_state": "PRUNED"})
                self.client.set_terminated(r.info.run_id, "KILLED")
            raise
        except BaseException as e:
            set_tags(self.client, trial_run, {"optuna_state": "FAIL", "error": repr(e)[:500]})
            self.client.set_terminated(trial_run, "KILLED" if isinstance(e, KeyboardInterrupt) else "FAILED")
            if isinstance(e, KeyboardInterrupt):  # stopped, not broken: the next command retries these parameters
                requeue(trial.study, trial.number, trial.params, trial.user_attrs)
            raise
        finally:
            trial.set_user_attr("finals", finals)
            trial.set_user_attr("runs", runs)
        value = float(np.mean(list(finals.values())))
        metrics = [Metric("objective", value, now_ms(), 0)]
        metrics += [Metric(f"final/{k}", v, now_ms(), 0) for k, v in finals.items()]
        self.client.log_batch(trial_run, metrics=metrics)
        set_tags(self.client, trial_run, {"optuna_state": "COMPLETE" if math.isfinite(value) else "FAIL"})
        self.client.set_terminated(trial_run, "FINISHED" if math.isfinite(value) else "FAILED")
        return value  # NaN: Optuna records the trial as FAIL
