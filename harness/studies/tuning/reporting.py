"""What a study leaves on its parent MLflow run (best parameters, importances, Optuna's plots) and the preset export."""

from __future__ import annotations

import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import optuna
from mlflow.entities import Metric, RunTag
from mlflow.tracking import MlflowClient
from optuna.trial import FrozenTrial, TrialState

from harness.studies.tuning.space import TuneSpec
from harness.studies.tuning.storage import storage_label
from harness.studies.tuning.tracking import child_runs, now_ms

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def log_best(client: MlflowClient, parent_id: str, study: optuna.Study) -> FrozenTrial | None:
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        return None
    best = study.best_trial
    step = len(complete)
    metrics = [Metric("best/value", float(best.value), now_ms(), step)]
    metrics += [Metric(f"best/{n}", float(v), now_ms(), step) for n, v in best.params.items()]
    client.log_batch(parent_id, metrics=metrics, tags=[RunTag("best_trial", str(best.number))])
    return best


def after_trial(client: MlflowClient, parent_id: str) -> Any:
    def callback(study: optuna.Study, trial: FrozenTrial) -> None:
        if trial.state == TrialState.COMPLETE:
            log_best(client, parent_id, study)

    return callback


MIN_TRIALS_FOR_IMPORTANCE = 10
"""fANOVA fits a random forest to (parameters -> objective); with fewer complete trials than
this its importances are an artefact of the few points (a smoke study printed them from 3)."""


def importance_refusal(complete: list[FrozenTrial]) -> str | None:
    """Why parameter importances of these complete trials would present noise as a finding, or None.

    Refused with fewer than ``MIN_TRIALS_FOR_IMPORTANCE`` trials, or when the objective's spread
    over trials (sample std) is not above its noise. The noise is the standard error of one
    trial's objective from the trial × run interaction of the runs' finals (user attribute
    ``finals``, ``TASK/sSEED`` -> final value). Every trial runs the same tasks and seeds, so a
    seed's offset common to all trials cancels between trials and is left out; what remains is
    the residual of a two-way fit (trial + run effects) with (T-1)(R-1) degrees of freedom, over
    the R runs of a trial. With one run per trial the noise is unknown, and only an objective
    that is constant over trials is refused.
    """
    if len(complete) < MIN_TRIALS_FOR_IMPORTANCE:
        return f"{len(complete)} complete trial(s); fANOVA needs at least {MIN_TRIALS_FOR_IMPORTANCE}"
    values = np.array([float(t.value) for t in complete])
    spread = float(values.std(ddof=1))
    keys = sorted(set.intersection(*(set(t.user_attrs.get("finals", {})) for t in complete)))
    if len(keys) >= 2:
        finals = np.array([[float(t.user_attrs["finals"][k]) for k in keys] for t in complete])  # [T, R]
        residual = finals - finals.mean(1, keepdims=True) - finals.mean(0, keepdims=True) + finals.mean()
        noise = float(np.sqrt((residual**2).sum() / ((len(complete) - 1) * (len(keys) - 1)) / len(keys)))
        if spread <= noise:
            return f"the objective's spread over trials (std {spread:.3g}) is within its seed noise (SE {noise:.3g})"
    elif spread <= 1e-12 * max(1.0, float(np.abs(values).max())):
        return f"the objective is {values[0]:.6g} in every trial"
    return None


def summarise(client: MlflowClient, parent_id: str, study: optuna.Study, spec: TuneSpec, seed: int | None) -> None:
    """Best parameters, parameter importances and Optuna's plots on the parent run."""
    trials = study.get_trials(deepcopy=False)
    counts = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    client.log_batch(parent_id, metrics=[Metric(f"trials/{k}", v, now_ms(), len(trials)) for k, v in counts.items()])
    best = log_best(client, parent_id, study)
    if best is None:
        return
    client.log_dict(
        parent_id,
        {
            "trial": best.number,
            "value": best.value,
            "metric": spec.metric,
            "params": best.params,
            "overrides": spec.param_overrides(best.params),
        },
        "best_params.json",
    )
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    importances: dict[str, float] = {}
    refusal = importance_refusal(complete) if spec.searched else None
    if refusal is not None:
        print(f"harness tune: parameter importances not reported: {refusal}", file=sys.stderr)
        client.log_batch(parent_id, tags=[RunTag("importance_skipped", refusal[:5000])])
    elif spec.searched:
        try:
            evaluator = optuna.importance.FanovaImportanceEvaluator(seed=seed)
            importances = optuna.importance.get_param_importances(study, evaluator=evaluator)
        except (ValueError, RuntimeError) as e:
            print(f"harness tune: parameter importances skipped: {e}", file=sys.stderr)
        if importances:
            client.log_batch(
                parent_id,
                metrics=[Metric(f"importance/{n}", float(v), now_ms(), len(complete)) for n, v in importances.items()],
            )
            client.log_dict(parent_id, importances, "importance.json")
    log_plots(client, parent_id, study, len(complete), bool(importances), spec.metric)


@dataclass(frozen=True)
class RunCurve:
    """One harness run of a trial: its meta-test metric against its own env steps."""

    trial: int
    state: TrialState
    value: float | None
    """The trial's objective (None unless it completed)."""
    env: str
    seed: int
    env_steps: np.ndarray
    """[E] env steps of the run's evaluations, increasing."""
    values: np.ndarray
    """[E] the metric at those steps."""


def run_curves(client: MlflowClient, study: optuna.Study, metric: str) -> list[RunCurve]:
    """The learning curve of every harness run of every trial (pruned and failed ones too, as far as they
    got), by trial number, env and seed. A step logged twice keeps its later value, as MLflow's latest metric."""
    curves = []
    for trial in study.get_trials(deepcopy=False):
        trial_run = trial.user_attrs.get("mlflow_run_id")
        if trial_run is None:
            continue
        for run in child_runs(client, trial_run):
            history = sorted(client.get_metric_history(run.info.run_id, metric), key=lambda m: (m.timestamp, m.step))
            by_step = {m.step: m.value for m in history}
            if not by_step:
                continue
            steps = np.array(sorted(by_step))
            value = float(trial.value) if trial.state == TrialState.COMPLETE and trial.value is not None else None
            curves.append(
                RunCurve(
                    trial.number,
                    trial.state,
                    value,
                    run.data.tags["env"],
                    int(run.data.tags["seed"]),
                    steps,
                    np.array([by_step[s] for s in steps], float),
                )
            )
    return sorted(curves, key=lambda c: (c.trial, c.env, c.seed))


def plot_run_curves(curves: list[RunCurve], metric: str) -> Figure:
    """One panel per env (returns of different tasks are not comparable), one line per harness run against
    its env steps; a completed trial's runs coloured by its objective, the others grey and dashed.

    Not the pruner's intermediate values, which are means over the runs started so far, indexed by the
    trial's evaluation count: they restart at every new run and drop where the second seed begins."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    envs = sorted({c.env for c in curves})
    values = [c.value for c in curves if c.value is not None]
    norm = Normalize(min(values), max(values) if max(values) > min(values) else min(values) + 1) if values else None
    cmap = colormaps["viridis"]
    figure = Figure(figsize=(max(4.8, 4.0 * len(envs)), 3.4), layout="constrained")
    for axes, env in zip(figure.subplots(1, len(envs), squeeze=False)[0], envs, strict=True):
        for c in (c for c in curves if c.env == env):
            done = c.value is not None and norm is not None
            colour, style = (cmap(norm(c.value)), "-") if done else ("0.6", "--")
            axes.plot(c.env_steps, c.values, style, color=colour, linewidth=1.0, marker=".", markersize=3)
        axes.set_title(f"{env}: one line per trial and seed", fontsize=9)
        axes.set_xlabel("env steps (of each run)")
        axes.set_ylabel(metric)
    if norm is not None:
        figure.colorbar(ScalarMappable(norm, cmap), ax=figure.axes, label="trial objective")
    trials = len({c.trial for c in curves})
    figure.suptitle(f"Learning curves of {trials} trial(s); grey dashed: pruned, failed or running", fontsize=9)
    return figure


def log_plots(
    client: MlflowClient, parent_id: str, study: optuna.Study, num_complete: int, importances: bool, metric: str
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as vis

    with tempfile.TemporaryDirectory() as d:
        curves = run_curves(client, study, metric)
        if curves:
            path = Path(d) / "learning_curves.png"
            plot_run_curves(curves, metric).savefig(path, dpi=100, bbox_inches="tight")
            client.log_artifact(parent_id, str(path), "plots")
    plots = {"optimization_history": (vis.plot_optimization_history, num_complete >= 1)}
    plots["parallel_coordinate"] = (vis.plot_parallel_coordinate, num_complete >= 2)
    plots["param_importances"] = (vis.plot_param_importances, importances)
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        for name, (plot, enough) in plots.items():
            if not enough:
                continue
            try:
                ax = plot(study)
            except (ValueError, RuntimeError) as e:
                print(f"harness tune: plot {name} skipped: {e}", file=sys.stderr)
                continue
            fig = ax.figure if hasattr(ax, "figure") else np.asarray(ax).flat[0].figure
            path = Path(d) / f"{name}.png"
            fig.savefig(path, dpi=100, bbox_inches="tight")
            plt.close(fig)
            client.log_artifact(parent_id, str(path), "plots")


def export_best(study: optuna.Study, spec: TuneSpec, name: str, directory: Path | None, url: str) -> Path:
    """Write the best trial's parameters as preset ``name`` (harness/config/presets.py)."""
    from harness.config.presets import save_preset

    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        raise ValueError(f"study {study.study_name!r} has no completed trial yet; nothing to export")
    best = study.best_trial
    source = {
        "study": study.study_name,
        "storage": storage_label(url),
        "trial": best.number,
        "value": best.value,
        "metric": spec.metric,
        **{k: v for k, v in spec.signature().items() if k != "metric"},
    }
    return save_preset(name, spec.param_overrides(best.params), method=spec.method, source=source, directory=directory)
