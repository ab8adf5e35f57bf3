"""``harness tune``: a real SQLite Optuna storage and a real SQLite MLflow store, toy smoke-budget trials."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import optuna
import pytest
from mlflow.tracking import MlflowClient
from optuna.distributions import FloatDistribution
from optuna.trial import TrialState

from harness.cli import main
from harness.config.presets import load_preset, save_preset
from harness.store.tracking import user_name
from harness.studies.tune import Fixed, Range, parse_space
from harness.studies.tuning import reporting
from harness.studies.tuning import storage as tune_storage
from tests.helpers import one_line_stderr

STUDY = "metacard-point-robot-wind-smoke"  # a dynamics family: λ acts (φ(s', z) with f and h)
TINY = ["--set", "schedule.num_iterations=1", "--set", "schedule.num_train_steps_per_itr=2"]
TWO_EVALS = ["--set", "schedule.num_iterations=2"]
ENV, METRIC = "point-robot-wind", "eval/test/return"
LOG_PLOTS = reporting.log_plots
SPACE = {
    "lambda": FloatDistribution(0.0, 1.0),
    "alpha": FloatDistribution(1e-3, 10.0, log=True),
    "beta": FloatDistribution(1e-4, 1.0, log=True),
}


class Tuner:
    """Runs ``harness tune`` in-process on the toy suite against stores in ``tmp``."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.uri = f"sqlite:///{tmp / 'mlflow.db'}"
        self.client = MlflowClient(self.uri)

    def storage(self, db: str = "optuna.db") -> str:
        return f"sqlite:///{self.tmp / db}"

    def __call__(self, *args: str, db: str = "optuna.db", code: int = 0) -> None:
        argv = ["tune", "--env", "point-robot-wind", *TINY, "--tracking-uri", self.uri, "--storage", self.storage(db)]
        assert main([*argv, *args]) == code

    def study(self, db: str = "optuna.db") -> optuna.Study:
        return optuna.load_study(study_name=STUDY, storage=self.storage(db))

    def runs(self, role: str) -> list:
        exp = self.client.get_experiment_by_name("metacard-tune")
        return self.client.search_runs([exp.experiment_id], f"tags.tune_role = '{role}'", max_results=1000)


@pytest.fixture
def tuner(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, _mlflow_template: Path) -> Tuner:
    monkeypatch.chdir(tmp_path)  # optuna.db, presets/ and MLflow artifacts land here
    shutil.copy(_mlflow_template, tmp_path / "mlflow.db")
    monkeypatch.setattr(reporting, "log_plots", lambda *args: None)  # ~2 s a command; one test checks them
    return Tuner(tmp_path)


def test_study_stores_trials_and_nests_one_mlflow_run_per_trial_under_the_parent(
    tuner: Tuner, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(reporting, "log_plots", LOG_PLOTS)
    tuner("--trials", "2", "--seeds", "0", "1", *TWO_EVALS)
    trials = tuner.study().trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    assert all(t.distributions == SPACE for t in trials)

    (parent,) = tuner.runs("study")
    assert parent.info.status == "FINISHED" and parent.data.tags["optuna_study_name"] == STUDY
    trial_runs = {int(r.data.tags["optuna_trial_number"]): r for r in tuner.runs("trial")}
    assert sorted(trial_runs) == [0, 1]
    harness_runs = tuner.runs("run")
    assert len(harness_runs) == 4  # 2 trials x 2 seeds
    for run in [parent, *trial_runs.values(), *harness_runs]:  # MLflow's Source and Created by, on every run
        assert run.data.tags["mlflow.source.name"] == "harness tune" and run.data.tags["mlflow.user"] == user_name()
    for t in trials:
        r = trial_runs[t.number]
        assert r.data.tags["mlflow.parentRunId"] == parent.info.run_id and r.info.status == "FINISHED"
        assert float(r.data.params["lambda"]) == pytest.approx(t.params["lambda"])
        assert float(r.data.params["algo.encoder.kl_weight"]) == pytest.approx(t.params["alpha"])
        children = [h for h in harness_runs if h.data.tags["mlflow.parentRunId"] == r.info.run_id]
        assert sorted(h.data.tags["seed"] for h in children) == ["0", "1"]
        for h in children:  # the curves: one meta-test evaluation per iteration
            assert len(tuner.client.get_metric_history(h.info.run_id, "eval/test/return")) == 2
            assert float(h.data.params["algo.beta"]) == pytest.approx(t.params["beta"])
        # the objective: mean over the trial's runs of the final meta-test return
        assert t.value == pytest.approx(sum(h.data.metrics["eval/test/return"] for h in children) / 2)
        assert len(t.intermediate_values) == 4 and t.intermediate_values[3] == pytest.approx(t.value)

    best = tuner.client.download_artifacts(parent.info.run_id, "best_params.json", str(tuner.tmp))
    assert json.loads(Path(best).read_text())["params"] == tuner.study().best_params
    plots = {a.path for a in tuner.client.list_artifacts(parent.info.run_id, "plots")}
    assert {"plots/optimization_history.png", "plots/parallel_coordinate.png", "plots/learning_curves.png"} <= plots
    assert "best/value" in parent.data.metrics  # importances of 2 trials would be noise: refused, and said so
    assert not any(key.startswith("importance/") for key in parent.data.metrics)
    assert parent.data.tags["importance_skipped"] == "2 complete trial(s); fANOVA needs at least 10"


def test_learning_curves_plot_each_run_of_each_trial_against_its_env_steps(mlflow_uri: str, tmp_path: Path) -> None:
    client = MlflowClient(mlflow_uri)
    experiment_id = client.create_experiment("fake-tune", artifact_location=str(tmp_path / "artifacts"))
    study = optuna.create_study(direction="maximize")  # in memory: two complete trials, one pruned
    for number, (state, seeds, evals) in enumerate([("COMPLETE", 2, 3), ("COMPLETE", 2, 3), ("PRUNED", 2, 1)]):
        trial_run = client.create_run(experiment_id, tags={"tune_role": "trial"}).info.run_id
        for seed in range(seeds):
            tags = {"mlflow.parentRunId": trial_run, "tune_role": "run", "env": ENV, "seed": str(seed)}
            run = client.create_run(experiment_id, tags=tags).info.run_id
            for i in range(evals):  # each run's evaluations at its own env steps 150, 300, 450
                client.log_metric(run, METRIC, 10.0 * number + seed + i, step=150 * (i + 1))
        value = 10.0 * number + 2.0 if state == "COMPLETE" else None
        # the pruner's view: evaluation index across the runs, 0-5 for 2 seeds x 3 evaluations
        pruner = {k: float(k) for k in range(seeds * evals)}
        attrs = {"mlflow_run_id": trial_run}
        study.add_trial(
            optuna.trial.create_trial(
                state=TrialState[state], value=value, intermediate_values=pruner, user_attrs=attrs
            )
        )

    curves = reporting.run_curves(client, study, METRIC)
    assert [(c.trial, c.seed) for c in curves] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    figure = reporting.plot_run_curves(curves, METRIC)
    (axes,) = (a for a in figure.axes if a.get_lines())  # one env, one panel (the other axes: the colour bar)
    lines = axes.get_lines()
    assert [line.get_xdata().tolist() for line in lines] == [[150, 300, 450]] * 4 + [[150]] * 2  # env steps, no 0-5
    assert [line.get_ydata().tolist() for line in lines[:2]] == [[0, 1, 2], [1, 2, 3]]  # seed 1 starts over at 150
    assert [line.get_linestyle() for line in lines] == ["-"] * 4 + ["--"] * 2  # pruned: dashed
    assert lines[0].get_color() == lines[1].get_color() != lines[2].get_color()  # coloured by trial objective
    assert axes.get_xlabel() == "env steps (of each run)" and axes.get_ylabel() == METRIC


def test_export_best_writes_a_preset_that_run_preset_applies(tuner: Tuner, capsys: pytest.CaptureFixture[str]) -> None:
    tuner("--trials", "1", "--space", "beta=0.02", "--export-best", "best")
    (trial,) = tuner.study().trials
    assert set(trial.params) == {"lambda", "alpha"}  # beta fixed, not searched
    preset = load_preset("best")
    assert preset == {
        "algo.lam": pytest.approx(trial.params["lambda"]),
        "algo.encoder.kl_weight": pytest.approx(trial.params["alpha"]),
        "algo.beta": 0.02,
    }
    assert json.loads((tuner.tmp / "presets" / "best.json").read_text())["source"]["study"] == STUDY

    run = ["run", "--method", "metacard", "--env", "point-robot", "--no-progress", "--tracking-uri", tuner.uri]
    assert main([*run, "--preset", "best", *TINY, "--set", "algo.beta=0.5", "--experiment", "preset"]) == 0
    exp = tuner.client.get_experiment_by_name("preset")
    (applied,) = tuner.client.search_runs([exp.experiment_id])
    assert float(applied.data.params["algo.lam"]) == pytest.approx(trial.params["lambda"])
    assert float(applied.data.params["algo.encoder.kl_weight"]) == pytest.approx(trial.params["alpha"])
    assert applied.data.params["algo.beta"] == "0.5"  # --set wins over the preset

    capsys.readouterr()
    assert main(["run", "--method", "pearl", "--env", "point-robot", "--preset", "best"]) == 2
    assert "was saved for method 'metacard', not 'pearl'" in one_line_stderr(capsys)


def test_restarting_the_command_continues_the_same_study_and_parent_run(
    tuner: Tuner, capsys: pytest.CaptureFixture[str]
) -> None:
    tuner("--trials", "1")
    (parent,) = tuner.runs("study")
    tuner("--trials", "1")
    trials = tuner.study().trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    assert trials[0].params != trials[1].params  # the restart's sampler does not repeat the first proposals
    (again,) = tuner.runs("study")
    assert again.info.run_id == parent.info.run_id
    assert {r.data.tags["mlflow.parentRunId"] for r in tuner.runs("trial")} == {parent.info.run_id}

    capsys.readouterr()
    tuner("--trials", "1", "--space", "lambda=0:0.5", code=2)
    assert "was created with other settings (space:" in one_line_stderr(capsys)


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_trial_left_running_by_a_dead_process_is_failed_and_retried(
    tuner: Tuner, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tune_storage, "HEARTBEAT_INTERVAL_S", 1)
    monkeypatch.setattr(tune_storage, "HEARTBEAT_GRACE_S", 1)
    tuner("--trials", "0")
    (parent,) = tuner.runs("study")
    storage = tune_storage.open_storage(tuner.storage())
    study = optuna.load_study(study_name=STUDY, storage=storage)
    dead = study.ask(SPACE)  # what a SIGKILLed worker leaves: RUNNING, heartbeat stopped, its MLflow run RUNNING
    storage.record_heartbeat(dead._trial_id)
    exp = parent.info.experiment_id
    orphan = tuner.client.create_run(exp, tags={"mlflow.parentRunId": parent.info.run_id}).info.run_id
    dead.set_user_attr("mlflow_run_id", orphan)
    time.sleep(2.2)

    tuner("--trials", "1")
    first, retry = tuner.study().trials
    assert first.state == TrialState.FAIL and retry.state == TrialState.COMPLETE
    assert retry.params == first.params and retry.user_attrs["retry_of"] == first.number
    orphan_run = tuner.client.get_run(orphan)
    assert orphan_run.info.status == "FAILED" and orphan_run.data.tags["stale"] == "true"


def test_two_worker_processes_share_one_study(tuner: Tuner) -> None:
    tuner("--trials", "3", "--workers", "2")
    trials = tuner.study().trials
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3
    assert sorted(t.user_attrs["worker"] for t in trials) == [0, 0, 1]
    assert len({tuple(t.params.values()) for t in trials}) == 3  # the workers' samplers differ
    (parent,) = tuner.runs("study")
    assert [r.data.tags["mlflow.parentRunId"] for r in tuner.runs("trial")] == [parent.info.run_id] * 3


def test_a_trial_below_the_median_is_pruned_at_its_first_evaluation(tuner: Tuner) -> None:
    tuner("--trials", "0", *TWO_EVALS)
    # a finished trial that was far better at every evaluation makes the median unreachable
    good = optuna.trial.create_trial(
        params={"lambda": 0.5, "alpha": 0.1, "beta": 0.01},
        distributions=SPACE,
        value=1e9,
        intermediate_values={0: 1e9, 1: 1e9},
    )
    tuner.study().add_trial(good)
    tuner("--trials", "1", *TWO_EVALS, "--pruner", "median", "--pruner-startup-trials", "1", "--pruner-warmup", "0")
    _, pruned = tuner.study().trials
    assert pruned.state == TrialState.PRUNED and list(pruned.intermediate_values) == [0]
    (trial_run,) = tuner.runs("trial")
    (harness_run,) = tuner.runs("run")
    for r in (trial_run, harness_run):
        assert r.info.status == "KILLED" and r.data.tags["pruned"] == "true"
    assert harness_run.data.tags["mlflow.parentRunId"] == trial_run.info.run_id


def test_seeded_sampler_proposes_the_same_first_trials_on_a_fresh_storage(tuner: Tuner) -> None:
    for db in ("a.db", "b.db"):
        tuner("--trials", "2", "--sampler-seed", "5", db=db)
    tuner("--trials", "1", "--sampler-seed", "6", db="c.db")
    a, b, c = ([t.params for t in tuner.study(db).trials] for db in ("a.db", "b.db", "c.db"))
    assert a == b and a[0] != c[0]


@pytest.mark.parametrize(
    ("space", "needle"),
    [
        (["lambda=0.5:0.5"], "--space lambda: low must be < high, got 0.5:0.5"),
        (["alpha=0:10:log"], "--space alpha: a log range needs low > 0, got 0:10"),
        (["lambda=-0.1:1"], "--space lambda: range must lie in [0, 1], got -0.1:1"),
        (["lambda=1.5"], "--space lambda: value must lie in [0, 1], got 1.5"),
        (["gamma=0:1"], "unknown search parameter 'gamma' in --space; valid: lambda, alpha, beta"),
        (["lambda=0:1:cubic"], "--space expects NAME=LOW:HIGH[:log], NAME=VALUE or NAME=off, got 'lambda=0:1:cubic'"),
        (["alpha=a:1"], "--space alpha: 'a' is not a number"),
        (["beta=1e-4:2:log"], "--space beta: high end 2 is refused by the config: beta must be in [0, 1.0]"),
        (["--set", "algo.lam=0.3"], "--set algo.lam conflicts with search parameter 'lambda'"),
        (["--env", "point-robot", "door-close"], "--env mixes Meta-World ML1 tasks"),
    ],
)
def test_invalid_search_spaces_are_refused_with_one_line(
    tuner: Tuner, capsys: pytest.CaptureFixture[str], space: list[str], needle: str
) -> None:
    args = space if space[0].startswith("--") else ["--space", *space]
    tuner("--trials", "1", *args, code=2)
    assert needle in one_line_stderr(capsys)
    assert not (tuner.tmp / "optuna.db").exists()  # refused before anything was created


def test_parse_space_keeps_defaults_for_unnamed_parameters() -> None:
    space = parse_space(["lambda=0.2:0.8", "beta=0.01"])
    assert space == {"lambda": Range(0.2, 0.8), "alpha": Range(1e-3, 10.0, log=True), "beta": Fixed(0.01)}
    assert parse_space(["lambda=off", "beta=off"]) == {"alpha": Range(1e-3, 10.0, log=True)}


def test_presets_load_by_name_or_path_and_refuse_bad_files(tmp_path: Path) -> None:
    path = save_preset("mine", {"algo.lam": 0.25}, method="metacard", directory=tmp_path)
    assert path == tmp_path / "mine.json"
    assert load_preset("mine", tmp_path) == load_preset(str(path)) == {"algo.lam": 0.25}
    with pytest.raises(ValueError, match="preset 'other' not found"):
        load_preset("other", tmp_path)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not valid JSON"):
        load_preset(str(tmp_path / "bad.json"))
    (tmp_path / "shape.json").write_text('{"algo.lam": 0.3}')
    with pytest.raises(ValueError, match='"overrides" object'):
        load_preset(str(tmp_path / "shape.json"))


@pytest.mark.parametrize("env", ["point-robot", "door-close"])
def test_a_named_lambda_is_refused_where_phi_has_no_z_and_accepted_with_variant_full(
    tuner: Tuner, capsys: pytest.CaptureFixture[str], env: str
) -> None:
    tuner("--env", env, "--space", "lambda=0:1", "--trials", "0", code=2)
    err = one_line_stderr(capsys)
    assert "--space lambda: algo.lam has no effect" in err and "phi_uses_z = false" in err
    assert not (tuner.tmp / "optuna.db").exists() or not optuna.get_all_study_names(tuner.storage())
    tuner("--env", env, "--space", "lambda=0:1", "--trials", "0", "--variant", "full")
    (study,) = optuna.get_all_study_names(tuner.storage())
    assert study == f"metacard-full-{env}-smoke"


def test_the_default_lambda_is_dropped_with_a_note_where_it_is_inert(
    tuner: Tuner, capsys: pytest.CaptureFixture[str]
) -> None:
    tuner("--env", "point-robot", "--trials", "1")
    assert "note: not searching lambda (algo.lam): it has no effect" in capsys.readouterr().err
    (trial,) = optuna.load_study(study_name="metacard-point-robot-smoke", storage=tuner.storage()).trials
    assert set(trial.params) == {"alpha", "beta"}


def test_trial_seeds_train_a_trials_seeds_together_for_the_same_value(
    tuner: Tuner, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import harness.run

    batches, run_seeds = [], harness.run.run_seeds

    def spy(cfgs, opts):  # noqa: ANN001, ANN202 - harness.run.run_seeds
        batches.append([c.seed for c in cfgs])
        return run_seeds(cfgs, opts)

    monkeypatch.setattr(harness.run, "run_seeds", spy)
    for db, flag in (("apart.db", []), ("together.db", ["--trial-seeds"])):
        tuner("--trials", "1", "--seeds", "0", "1", *TWO_EVALS, *flag, db=db)
    assert batches == [[0], [1], [0, 1]]
    (apart,), (together,) = tuner.study("apart.db").trials, tuner.study("together.db").trials
    assert together.state == TrialState.COMPLETE and together.params == apart.params  # same sampler seed
    assert together.value == pytest.approx(apart.value, rel=1e-6)
    assert together.user_attrs["finals"] == pytest.approx(apart.user_attrs["finals"], rel=1e-6)
    assert (apart.user_attrs["trial_seeds"], together.user_attrs["trial_seeds"]) == (False, True)
    # intermediate values: every started run's latest evaluation, the two seeds in turn at each iteration
    evals = [
        [m.value for m in tuner.client.get_metric_history(together.user_attrs["runs"][f"{ENV}/s{seed}"], METRIC)]
        for seed in (0, 1)
    ]
    (a0, a1), (b0, b1) = evals
    expected = [a0, (a0 + b0) / 2, (a1 + b0) / 2, (a1 + b1) / 2]
    assert list(together.intermediate_values.values()) == pytest.approx(expected, rel=1e-9)
    assert expected[-1] == pytest.approx(together.value, rel=1e-9)


def test_a_bare_postgresql_url_without_its_driver_names_the_one_to_use() -> None:
    # SQLAlchemy 2.1 reads postgresql:// as psycopg 3; the [cluster] extra installs psycopg2, so the error says
    # which URL works with it (no server is reached: the driver import fails first).
    with pytest.raises(tune_storage.TrackingError, match=r"postgresql\+psycopg2://.*\[cluster\]"):
        tune_storage.open_storage("postgresql://harness:pw@127.0.0.1:1/optuna")
