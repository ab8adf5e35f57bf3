"""The paper's studies: a grid of runs, then the tables and figures rendered from MLflow.

- ``paper_table``: every registered method × the 8 ML1 tasks (``suite="mujoco"``: the 6 MuJoCo
  tasks) × seeds 0 1 2 → Table 1, aggregates, learning curves (Figs. 2–5).
- ``ablation``: MetaCARD with and without L_CARD (variants ``default``, ``no-lcard``; ``--variants``
  adds e.g. ``full``) → Fig. 7.
- ``tsne``: MetaCARD, PEARL, SFC, CCM (those registered) on plate-slide → each finished run's
  checkpoint is meta-tested again with many trials on 10 test tasks (`harness.latents`), the
  posterior means are logged as ``latents_tsne.npz`` and embedded → Fig. 6 with separation scores.

Each study runs its grid (`harness.studies.executors.run_grid`: FINISHED cells are reused, interrupted
ones resume, a failing cell fails alone), renders what finished into ``reports/out/<study>/``
and logs those files to one "report" run in the sibling experiment ``<experiment>-reports``
(tag ``kind=report``; no method/env/seed tags, so ``reports`` skips it; not in the study's own
experiment, whose charts grouped by method would show it as "Unassigned").
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from harness.config.registry import method_names
from harness.store import tracking
from harness.store.tracking import default_tracking_uri, report_experiment_name
from harness.studies import report
from harness.studies.executors import (
    CellResult,
    Outcome,
    absolute_tracking_uri,
    make_executor,
    print_progress,
    run_grid,
)
from harness.studies.grid import DEFAULT_VARIANT, Cell, expand
from harness.suites import ML1_ENVS, MUJOCO_ENVS

STUDY_NAMES = ("paper_table", "ablation", "tsne")
SUITES = {"ml1": ML1_ENVS, "mujoco": MUJOCO_ENVS}
ABLATION_VARIANTS = (DEFAULT_VARIANT, "no-lcard")
TSNE_METHODS = ("metacard", "pearl", "sfc", "ccm")
TSNE_ENV = "plate-slide"  # the paper's Fig. 6 used faucet-close, whose goal the first observation reveals
TSNE_TRIALS = {"smoke": 2}
"""Default ``tsne_trials`` by budget, else `TSNE_TRIALS_DEFAULT`. Smoke: 2, the fewest latents per task the
separation scores take: an ML1 smoke run then embeds in about 20 s of one core (20 trials: over 3 minutes)."""
TSNE_TRIALS_DEFAULT = 20
TSNE_ARTIFACT = "latents_tsne.npz"
"""The embedding's artifact name; `reports export` copies it into a results record (reports.results names it too:
harness reaches reports only through studies/report.py)."""
REPORT_DIR = Path("reports") / "out"


@dataclass(frozen=True)
class StudyOptions:
    """What ``harness study NAME`` takes; None means the study's default."""

    budget: str = "smoke"
    seeds: tuple[int, ...] | None = None
    """Default 0 1 2 (tsne: 0)."""
    methods: tuple[str, ...] | None = None
    """Default: paper_table every registered method; ablation metacard; tsne those of `TSNE_METHODS` registered."""
    envs: tuple[str, ...] | None = None
    """Default: the suite's tasks (tsne: `TSNE_ENV`)."""
    variants: tuple[str, ...] | None = None
    """Method variants of every cell; default: ablation `ABLATION_VARIANTS`, the others ``default``."""
    suite: str = "ml1"
    """paper_table and ablation: "ml1" (8 Meta-World tasks) or "mujoco" (6 tasks)."""
    workers: int | None = None
    """Local worker processes (default one per core); excludes ``scheduler``."""
    scheduler: str | None = None
    """Dask scheduler address, e.g. ``tcp://host:8786``."""
    tracking_uri: str | None = None
    """Default $MLFLOW_TRACKING_URI, else sqlite:///<cwd>/mlflow.db."""
    experiment: str | None = None
    """Default paper-table-ml1 / paper-table-mujoco / ablation; tsne: the paper table's (reuses its runs)."""
    checkpoint_dir: Path = Path("checkpoints")
    out_dir: Path | None = None
    """Default reports/out/<study> (paper_table with suite mujoco: reports/out/paper_table-mujoco)."""
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Dotted config overrides for every cell, as ``harness run --set``."""
    fresh: bool = False
    """Retrain every cell even if an identical run finished (and recompute t-SNE latents)."""
    tsne_trials: int | None = None
    """tsne: independent protocol trials per test task, i.e. latent points per task; default by budget
    (`TSNE_TRIALS`: smoke 2, else 20)."""
    device: str = "cpu"
    """Where every cell trains (docs/device.md); not part of the cells' config hashes."""
    precision: str = "fp32"
    """fp32 or bf16 (SAC-family updates; on-policy cells refuse bf16); part of the cells' config hashes."""
    tsne_tasks: int = 10
    """tsne: test tasks embedded (the first ones of the suite's test list)."""
    bootstrap_reps: int = 2000
    progress: bool = True
    """One line per finished cell on stderr."""
    batch_seeds: bool | None = None
    """Train the seeds of each cell together in one job, as one batched agent
    (`harness.studies.executors.run_grid`); None: on when the study's device is a CUDA device."""
    results_dir: Path | None = None
    """Export each cell's run into this results dataset the moment it ends (or is reused), as ``harness run
    --results``; None: export nothing."""

    def trials_per_task(self) -> int:
        """``tsne_trials`` with its default for the budget resolved."""
        if self.tsne_trials is not None:
            return self.tsne_trials
        return TSNE_TRIALS.get(self.budget, TSNE_TRIALS_DEFAULT)

    def seeds_batched(self) -> bool:
        """``batch_seeds`` with its default resolved (``device="auto"`` by `resolve_device`)."""
        if self.batch_seeds is not None:
            return self.batch_seeds
        from metacard.core.device import resolve_device

        return resolve_device(self.device).type == "cuda"


@dataclass(frozen=True)
class Plan:
    study: str
    methods: tuple[str, ...]
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    variants: tuple[str, ...]
    experiment: str
    out_dir: Path
    results_dir: Path | None = None


@dataclass(frozen=True)
class StudyResult:
    plan: Plan
    tracking_uri: str
    executor: str
    cells: list[CellResult]
    wall_s: float
    files: dict[str, Path]
    report_run_id: str
    render_errors: list[str]
    embed_failures: list[Outcome] = field(default_factory=list)
    separation: dict[str, dict[str, float]] = field(default_factory=dict)
    """tsne: panel title -> {"silhouette", "probe_accuracy"}."""
    published: list[tuple[Path, str]] = field(default_factory=list)
    """``results_dir``: (file, "written" / "unchanged" / "replaced") per exported cell, in the order they ended."""
    publish_errors: list[str] = field(default_factory=list)
    """``results_dir``: one line per cell whose file held other values (left as it was)."""

    def count(self, *statuses: str) -> int:
        return sum(c.status in statuses for c in self.cells)

    @property
    def ok(self) -> bool:
        problems = (self.render_errors, self.embed_failures, self.publish_errors)
        return not self.count("failed") and not any(problems)


def make_plan(study: str, opts: StudyOptions) -> Plan:
    """The grid and destinations of ``study`` under ``opts`` (defaults filled in); no side effects."""
    if study not in STUDY_NAMES:
        raise ValueError(f"unknown study {study!r}; valid: {', '.join(STUDY_NAMES)}")
    if opts.suite not in SUITES:
        raise ValueError(f"unknown suite {opts.suite!r}; valid: {', '.join(SUITES)}")
    suite_envs = SUITES[opts.suite]
    if study == "paper_table":
        methods, envs, variants = method_names(), suite_envs, (DEFAULT_VARIANT,)
        experiment = f"paper-table-{opts.suite}"
        out_name = "paper_table" if opts.suite == "ml1" else f"paper_table-{opts.suite}"
    elif study == "ablation":
        methods, envs, variants = ("metacard",), suite_envs, ABLATION_VARIANTS
        experiment = out_name = "ablation"
    else:
        registered = method_names()
        methods = tuple(m for m in TSNE_METHODS if m in registered)
        envs, variants, out_name = (TSNE_ENV,), (DEFAULT_VARIANT,), "tsne"
        # the paper table's experiment of the env's suite: its finished runs are reused
        experiment = "paper-table-mujoco" if (opts.envs or envs)[0] in MUJOCO_ENVS else "paper-table-ml1"
    default_seeds = (0,) if study == "tsne" else (0, 1, 2)
    return Plan(
        study,
        tuple(opts.methods or methods),
        tuple(opts.envs or envs),
        tuple(default_seeds if opts.seeds is None else opts.seeds),
        tuple(opts.variants or variants),
        opts.experiment or experiment,
        opts.out_dir or REPORT_DIR / out_name,
        opts.results_dir,
    )


def paper_table(opts: StudyOptions = StudyOptions()) -> StudyResult:
    return run_study("paper_table", opts)


def ablation(opts: StudyOptions = StudyOptions()) -> StudyResult:
    return run_study("ablation", opts)


def tsne(opts: StudyOptions = StudyOptions()) -> StudyResult:
    return run_study("tsne", opts)


def run_study(study: str, opts: StudyOptions) -> StudyResult:
    """Run (or reuse) the study's grid, render what finished, log the files to the report run.

    Raises for problems of the whole study (bad names or overrides, unreachable store or
    scheduler) before any cell runs; a failing cell or an unrenderable figure is recorded instead.
    """
    from harness.run import RunOptions
    from metacard.core.device import resolve_device

    start = time.perf_counter()
    resolve_device(opts.device)  # an unavailable device is one error for the study, not one per cell
    batched = opts.seeds_batched()
    plan = make_plan(study, opts)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per download otherwise
    uri = absolute_tracking_uri(opts.tracking_uri or default_tracking_uri())
    cells = _expand(plan, opts)
    executor = make_executor(opts.workers, opts.scheduler)
    run_opts = RunOptions(
        uri, plan.experiment, opts.checkpoint_dir, fresh=opts.fresh, progress=False, device=opts.device
    )
    progress = print_progress(len(cells)) if opts.progress else None
    publisher = Publisher(uri, plan.results_dir, progress, hold=study == "tsne")
    results = run_grid(cells, run_opts, executor, publisher, batch_seeds=batched)

    files, errors = report.render_tables(
        uri,
        plan.out_dir,
        plan.experiment,
        budget=opts.budget,
        methods=plan.methods,
        envs=plan.envs,
        reps=opts.bootstrap_reps,
    )
    embed_failures: list[Outcome] = []
    separation: dict[str, dict[str, float]] = {}
    if study == "tsne":
        embed_failures = _embed_all(uri, results, opts, executor)
        publisher.publish_held()
        for env in plan.envs:
            try:
                tsne_files, scores = render_tsne_latents(uri, plan.out_dir, env, results)
            except ValueError as exc:  # reports' ReportInputError: nothing embedded for this env
                errors.append(f"t-SNE of {env}: {exc}")
                continue
            files.update(tsne_files)
            separation.update(scores)
    failures = _write_failures(plan.out_dir, results, embed_failures)
    if failures is not None:
        files[failures.name] = failures
    wall = time.perf_counter() - start
    report_id = log_report(uri, plan, opts, results, files, wall)
    how = executor.description + (", seeds of a cell batched" if batched else "")
    return StudyResult(
        plan, uri, how, results, wall, files, report_id, errors, embed_failures, separation, *publisher.outcomes()
    )


class Publisher:
    """``run_grid``'s ``on_result``: the progress line, then (with a results dataset) the cell's export the minute
    it ends, so a long study loses no finished result to a crash or a killed machine. A file holding other values
    is one error line, not an exception: the cells still running go on. With ``hold`` the exports wait for
    `publish_held` (the tsne study: each file is written once, with the ``latents_tsne`` its run gets after the
    grid)."""

    def __init__(
        self, uri: str, root: Path | None, progress: Callable[[CellResult], None] | None, hold: bool = False
    ) -> None:
        self.uri, self.root, self.progress, self.hold = uri, root, progress, hold
        self.held: list[CellResult] = []
        self.published: list[tuple[Path, str]] = []
        self.errors: list[str] = []

    def __call__(self, res: CellResult) -> None:
        if self.progress is not None:
            self.progress(res)
        if self.root is None or res.failed or res.run_id is None:
            return
        if self.hold:
            self.held.append(res)
        else:
            self._publish(res.cell.name, res.run_id)

    def publish_held(self) -> None:
        for res in self.held:
            self._publish(res.cell.name, str(res.run_id))
        self.held = []

    def _publish(self, name: str, run_id: str) -> None:
        assert self.root is not None  # only cells of a study with a results dataset get here
        try:
            self.published.append(report.publish_run(self.uri, run_id, self.root))
        except ValueError as exc:  # reports' ResultsError: the file holds other values
            self.errors.append(f"{name}: {exc}")

    def outcomes(self) -> tuple[list[tuple[Path, str]], list[str]]:
        return self.published, self.errors


def _expand(plan: Plan, opts: StudyOptions) -> list[Cell]:
    """The grid's cells; when a study of several methods is refused, the error names the method that
    refused it (a ``--set`` key only some methods have said nothing about which one)."""
    rest = (plan.envs, plan.seeds, opts.budget, plan.variants, opts.overrides, 1, opts.precision)
    try:
        return expand(plan.methods, *rest)
    except ValueError:
        if len(plan.methods) > 1:
            for method in plan.methods:
                try:
                    expand((method,), *rest)
                except ValueError as own:
                    raise ValueError(f"method {method}: {own}") from None
        raise  # not one method's: e.g. a duplicate in the grid


# ---- rendering ------------------------------------------------------------------------------


def _write_failures(out_dir: Path, results: list[CellResult], embed_failures: list[Outcome]) -> Path | None:
    """Tracebacks of the failed cells and embeddings (the summary shows their first lines only)."""
    path = out_dir / "failed_cells.txt"
    failed = [r for r in results if r.failed]
    if not failed and not embed_failures:
        path.unlink(missing_ok=True)  # from an earlier run of the study
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = [f"## {r.cell.name} ({r.cell.config.config_hash})\n{r.traceback or r.error}\n" for r in failed]
    parts += [f"## t-SNE latents of {o.name}\n{o.traceback or o.error}\n" for o in embed_failures]
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def _report_key(plan: Plan, opts: StudyOptions) -> str:
    what = {
        "study": plan.study,
        "budget": opts.budget,
        "methods": plan.methods,
        "envs": plan.envs,
        "seeds": plan.seeds,
        "variants": plan.variants,
        "overrides": {k: str(v) for k, v in sorted(opts.overrides.items())},
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def log_report(
    uri: str, plan: Plan, opts: StudyOptions, results: list[CellResult], files: Mapping[str, Path], wall_s: float
) -> str:
    """Log ``files`` to the study's report run, in experiment ``<plan.experiment>-reports``
    (`harness.store.tracking.open_report_experiment`): the same run for the same study selection, so
    rerunning a finished study adds no run. Tags describe the study; no benchmark tags.

    The first render creates the run (tag ``kind=report``) with the ``study.*`` tags of that
    render, and ends it. A later render keeps them (and the run's status and duration: the
    first render's) and adds a render record instead: ``renders/render-N.json`` (time, cell
    counts, wall time, files) and tags ``render.count`` and ``render.last_*``; the files and the
    Table 1 note are replaced by the new ones.
    """
    import datetime

    from mlflow.entities import RunTag

    from harness.store.tracking import create_run, open_report_experiment

    client, experiment_id = open_report_experiment(uri, plan.experiment)
    key = _report_key(plan, opts)
    found = client.search_runs([experiment_id], f"tags.kind = 'report' and tags.report_key = '{key}'", max_results=1)
    counts = {s: sum(r.status == s for r in results) for s in ("finished", "resumed-finished", "reused", "failed")}
    tags: dict[str, str] = {}
    if found:
        run_id = found[0].info.run_id
        number = int(found[0].data.tags.get("render.count", "1")) + 1
    else:
        run_id = create_run(client, experiment_id, f"report-{plan.study}", {"kind": "report", "report_key": key})
        number = 1
        tags = {
            "study": plan.study,
            "study.budget": opts.budget,
            "study.methods": " ".join(plan.methods),
            "study.envs": " ".join(plan.envs),
            "study.seeds": " ".join(map(str, plan.seeds)),
            "study.variants": " ".join(plan.variants),
            "study.overrides": json.dumps(dict(opts.overrides), sort_keys=True, default=str),
            "study.wall_s": f"{wall_s:.1f}",
            **{f"study.cells_{status}": str(n) for status, n in counts.items()},
        }
    at = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    record = {"render": number, "at": at, "wall_s": round(wall_s, 1), "cells": counts, "files": sorted(files)}
    tags |= {"render.count": str(number), "render.last_at": at, "render.last_wall_s": f"{wall_s:.1f}"}
    tags |= {f"render.last_cells_{status}": str(n) for status, n in counts.items()}
    if "table1.md" in files:
        tags["mlflow.note.content"] = files["table1.md"].read_text(encoding="utf-8")
    client.log_batch(run_id, tags=[RunTag(k, v[:5000]) for k, v in tags.items()])  # MLflow caps tag values
    client.log_dict(run_id, record, f"renders/render-{number}.json")
    for path in files.values():
        client.log_artifact(run_id, str(path))
    if not found:
        client.set_terminated(run_id, "FINISHED")
    return run_id


# ---- t-SNE latents --------------------------------------------------------------------------


@dataclass(frozen=True)
class EmbedJob:
    config: Any
    """The cell's `RunConfig` (its hash must match the checkpoint's)."""
    run_id: str
    tracking_uri: str
    num_trials: int
    num_tasks: int


def embed_latents(job: EmbedJob) -> str:
    """Download a finished run's checkpoint artifact, embed its first ``num_tasks`` test tasks
    ``num_trials`` times (`harness.latents.embed_run`) and log the latents as ``latents_tsne.npz``
    (keys as ``latents.npz``: z [K, Z], task_index [K], split [K]; K = tasks × trials), with the two
    references of the separation score: ``context_features`` [K, 2·O + A + 1] and ``z_untrained`` [K, Z]."""
    from harness.latents import embed_run

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    client = tracking.client(job.tracking_uri)
    with TemporaryDirectory() as tmp:
        # weights-only (checkpoint.load): an artifact written by anyone with access to the server runs no code
        path = Path(client.download_artifacts(job.run_id, "checkpoints/checkpoint.pt", tmp))
        latents = embed_run(job.config, path, job.num_trials, job.num_tasks, f"checkpoint of run {job.run_id}")
        client.log_artifact(job.run_id, str(latents.save(Path(tmp) / TSNE_ARTIFACT)))
    client.log_batch(job.run_id, tags=_tsne_tags(job))
    return job.run_id


def _tsne_tags(job: EmbedJob) -> list[Any]:
    from mlflow.entities import RunTag

    return [RunTag("tsne.trials", str(job.num_trials)), RunTag("tsne.tasks", str(job.num_tasks))]


def _embed_all(uri: str, results: list[CellResult], opts: StudyOptions, executor: Any) -> list[Outcome]:
    """Embed every finished cell not embedded yet with these trial/task counts; the failures."""
    client = tracking.client(uri)
    jobs, names = [], []
    for res in results:
        if res.run_id is None:
            continue
        job = EmbedJob(res.cell.config, res.run_id, uri, opts.trials_per_task(), opts.tsne_tasks)
        tags = client.get_run(res.run_id).data.tags
        if not opts.fresh and all(tags.get(t.key) == t.value for t in _tsne_tags(job)):
            continue  # embedded before with the same counts
        jobs.append(job)
        names.append(res.cell.name)
    if not jobs:
        return []
    return [o for o in executor.map(embed_latents, jobs, names, _embed_progress(jobs, opts)) if not o.ok]


def _embed_progress(jobs: list[EmbedJob], opts: StudyOptions) -> Any:
    """Progress of the embedding step on stderr: a line when it starts, then one per run embedded (or
    failed) with its own wall time and the seconds since the step began; None without progress."""
    if not opts.progress:
        return None
    total, width, start = len(jobs), len(str(len(jobs))), time.perf_counter()
    print(
        f"t-SNE latents: {total} run(s), {jobs[0].num_trials} trials × {jobs[0].num_tasks} test tasks each",
        file=sys.stderr,
        flush=True,
    )

    def show(index: int, outcome: Outcome) -> None:
        del index  # the outcome names its run
        done.append(outcome.name)
        detail = f"failed: {outcome.error}" if outcome.error else "embedded"
        elapsed = time.perf_counter() - start
        print(
            f"t-SNE latents [{len(done):>{width}}/{total}] {outcome.name}: {detail}"
            f" ({outcome.wall_s:.1f} s; {elapsed:.1f} s elapsed)",
            file=sys.stderr,
            flush=True,
        )

    done: list[str] = []
    return show


def render_tsne_latents(
    uri: str, out_dir: Path, env: str, results: list[CellResult], random_state: int = 0
) -> tuple[dict[str, Path], dict[str, dict[str, float]]]:
    """Fig. 6 from the ``latents_tsne.npz`` of the study's runs on ``env`` (per method and
    variant its smallest seed): ``tsne_<env>.png`` and ``tsne_<env>.md``, with the scores by panel."""
    runs: dict[tuple[str, str], tuple[int, str]] = {}
    for r in sorted((r for r in results if r.run_id is not None and r.cell.env == env), key=lambda r: -r.cell.seed):
        runs[(r.cell.method, r.cell.variant)] = (r.cell.seed, str(r.run_id))
    return report.render_tsne(uri, out_dir, env, runs, TSNE_ARTIFACT, random_state)


# ---- summary --------------------------------------------------------------------------------


def format_summary(result: StudyResult) -> str:
    plan = result.plan
    resumed = result.count("resumed-finished")
    lines = [
        f"study {plan.study}: {len(result.cells)} cells in experiment {plan.experiment} of {result.tracking_uri}"
        f" ({result.executor})",
        f"  finished {result.count('finished', 'resumed-finished')}"
        + (f" ({resumed} resumed)" if resumed else "")
        + f", reused {result.count('reused')}, failed {result.count('failed')}; wall time {result.wall_s:.1f} s",
    ]
    failed = [c for c in result.cells if c.failed]
    if failed or result.embed_failures:
        lines.append("  failed:")
        lines += [f"    {c.cell.name}: {c.error}" for c in failed]
        lines += [f"    t-SNE latents of {o.name}: {o.error}" for o in result.embed_failures]
        if "failed_cells.txt" in result.files:
            lines.append(f"  tracebacks: {result.files['failed_cells.txt']}")
    lines += [f"  render error: {e}" for e in result.render_errors]
    if result.published or result.publish_errors:
        written = sum(status != "unchanged" for _, status in result.published)
        lines.append(f"  results in {plan.results_dir}: {written} written, {len(result.published) - written} unchanged")
        lines += [f"  results error: {e}" for e in result.publish_errors]
    if result.files:
        lines.append(f"  files in {plan.out_dir}: {' '.join(sorted(result.files))}")
    lines.append(f"  report run {result.report_run_id} in experiment {report_experiment_name(plan.experiment)}")
    if "table1.md" in result.files:
        lines += ["", result.files["table1.md"].read_text(encoding="utf-8").rstrip()]
    for name in sorted(result.files):
        if name.startswith("tsne_") and name.endswith(".md"):
            lines += ["", result.files[name].read_text(encoding="utf-8").rstrip()]
    return "\n".join(lines)
