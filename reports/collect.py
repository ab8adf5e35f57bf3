"""Tracked runs -> tidy pandas frames, from any MLflow store.

Schema read (what the harness writes): one run per (method, variant, env, seed, budget)
with tags ``method, variant, env, suite, seed, budget, config_hash, git_sha, kind``; metrics
``eval/{train,test}/{success_rate,return}`` stepped by environment steps; an optional
``latents.npz`` artifact. Runs lacking one of ``REQUIRED_TAGS`` (a tuning study's parent
run, a report run) are not benchmark runs and are skipped.

``kind`` says what a run is for: ``run`` (a single or study run: what tables report),
``trial`` (a tuning trial's harness run: same tags, other hyperparameters) or ``report``.
Runs logged before the tag existed count as ``run``, except nested tuning runs (tag
``tune_role``), which count as ``trial``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlparse

import pandas as pd
from mlflow import MlflowClient
from mlflow.entities import Run, ViewType
from mlflow.exceptions import MlflowException

from reports.errors import ReportInputError
from reports.labels import KINDS, SPLITS

REQUIRED_TAGS: tuple[str, ...] = ("method", "variant", "env", "suite", "seed", "budget")
OPTIONAL_TAGS: tuple[str, ...] = ("config_hash", "git_sha")

EVAL_METRICS: tuple[str, ...] = tuple(
    f"eval/{split}/{metric}" for split in SPLITS for metric in ("success_rate", "return", "return_episode_1")
)
"""Final values read per run; ``return_episode_1`` (the first, prior-belief episode) gives the ablation's
adaptation gain."""
RUN_COLUMNS: tuple[str, ...] = (
    ("run_id", "experiment", "status", "kind", "start_time", "end_time") + REQUIRED_TAGS + OPTIONAL_TAGS + EVAL_METRICS
)
CURVE_COLUMNS: tuple[str, ...] = (
    "run_id", "method", "variant", "env", "suite", "seed", "budget", "split", "metric", "step", "value"
)  # fmt: skip

_PAGE_SIZE = 1000


def metric_key(split: str, metric: str) -> str:
    """The tracked key of an evaluation metric, e.g. ``eval/test/success_rate``."""
    return f"eval/{split}/{metric}"


@contextmanager
def _tracking_errors(tracking_uri: str) -> Iterator[None]:
    """Turn store failures (unreachable server, bad URI, schema errors) into one clear error."""
    try:
        yield
    except MlflowException as error:
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ReportInputError(f"cannot read MLflow store {tracking_uri}: {first_line}") from error


def connect(tracking_uri: str) -> MlflowClient:
    """A client for ``tracking_uri``. A local store (``sqlite:///path``, a folder) must
    exist: MLflow would silently create an empty one, and an empty table is worse than an
    error."""
    scheme = urlparse(tracking_uri).scheme
    if scheme == "sqlite":
        path = Path(tracking_uri.removeprefix("sqlite:///").split("?")[0])
        if not path.is_file():
            raise ReportInputError(f"no MLflow store at {path} (from {tracking_uri})")
    elif scheme in ("", "file") and not Path(urlparse(tracking_uri).path).is_dir():
        raise ReportInputError(f"no MLflow store at {tracking_uri}")
    with _tracking_errors(tracking_uri):
        return MlflowClient(tracking_uri=tracking_uri)


def _experiments(client: MlflowClient, experiment_names: Sequence[str] | None) -> dict[str, str]:
    """Experiment id -> name: the named ones (each must exist), or all active ones."""
    if experiment_names is not None:
        found = {}
        for name in experiment_names:
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                have = sorted(_experiments(client, None).values())
                shown = ", ".join(have[:10]) + (f" and {len(have) - 10} more" if len(have) > 10 else "")
                raise ReportInputError(f"no experiment named {name!r} in the store; it has: {shown or 'none'}")
            found[experiment.experiment_id] = name
        return found
    found, token = {}, None
    while True:
        page = client.search_experiments(max_results=_PAGE_SIZE, page_token=token)
        found.update({experiment.experiment_id: experiment.name for experiment in page})
        token = page.token
        if not token:
            return found


def _search_runs(client: MlflowClient, experiment_ids: list[str], include_unfinished: bool) -> list[Run]:
    """All active runs of the experiments, FINISHED ones only unless ``include_unfinished``."""
    query = "" if include_unfinished else "attributes.status = 'FINISHED'"
    runs, token = [], None
    while True:
        page = client.search_runs(
            experiment_ids,
            filter_string=query,
            run_view_type=ViewType.ACTIVE_ONLY,
            max_results=_PAGE_SIZE,
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def run_kind(tags: dict[str, str]) -> str:
    """The ``kind`` of a run from its tags (see the module docstring for untagged runs)."""
    return tags.get("kind") or ("trial" if "tune_role" in tags else "run")


def _run_row(run: Run, experiment_names: dict[str, str]) -> dict[str, object] | None:
    tags = run.data.tags
    if any(tag not in tags for tag in REQUIRED_TAGS):
        return None
    try:
        seed = int(tags["seed"])
    except ValueError as error:
        raise ReportInputError(f"run {run.info.run_id} has a non-integer seed tag {tags['seed']!r}") from error
    row: dict[str, object] = {
        "run_id": run.info.run_id,
        "experiment": experiment_names[run.info.experiment_id],
        "status": run.info.status,
        "kind": run_kind(tags),
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,  # ms since the epoch; None while running
    }
    row.update({tag: tags[tag] for tag in REQUIRED_TAGS})
    row["seed"] = seed
    row.update({tag: tags.get(tag) for tag in OPTIONAL_TAGS})
    # MLflow keeps as a run's metric the value at the greatest step (ties: the latest
    # timestamp), i.e. the final value; no history fetch is needed.
    row.update({key: run.data.metrics.get(key, float("nan")) for key in EVAL_METRICS})
    return row


def load_runs(
    tracking_uri: str,
    experiment_names: Sequence[str] | None = None,
    include_unfinished: bool = False,
    kinds: Sequence[str] | None = ("run",),
) -> pd.DataFrame:
    """One row per benchmark run: ``RUN_COLUMNS`` (tags, ``seed`` as int, and the final
    value of each ``EVAL_METRICS`` key, NaN where the run never logged it).

    ``experiment_names=None`` reads every active experiment. Only FINISHED runs are kept
    unless ``include_unfinished``; only runs of ``kinds`` (default ``run``: tuning trials
    are left out; None keeps every kind). Raises ``ReportInputError`` for an unreachable
    store or an unknown experiment.
    """
    unknown = sorted(set(kinds or ()) - set(KINDS))
    if unknown:
        raise ReportInputError(f"unknown run kind(s) {unknown}; valid: {', '.join(KINDS)}")
    client = connect(tracking_uri)
    with _tracking_errors(tracking_uri):
        names = _experiments(client, experiment_names)
        runs = _search_runs(client, list(names), include_unfinished) if names else []
    rows = [row for row in (_run_row(run, names) for run in runs) if row is not None]
    frame = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
    if kinds is not None:
        frame = frame[frame["kind"].isin(kinds)]
    frame["seed"] = frame["seed"].astype(int)
    return frame.sort_values(["method", "variant", "env", "seed", "budget"], ignore_index=True)


def load_curves(
    tracking_uri: str,
    experiment_names: Sequence[str] | None = None,
    include_unfinished: bool = False,
    runs: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """Evaluation histories in long form: ``CURVE_COLUMNS``, one row per (run, split,
    metric, step); ``step`` is environment steps. A step logged twice keeps its latest value.

    ``runs``: a (possibly filtered) frame from ``load_runs``; when given, exactly its runs
    are read and ``experiment_names``/``include_unfinished`` are not used.
    """
    if runs is None:
        runs = load_runs(tracking_uri, experiment_names, include_unfinished)
    client = connect(tracking_uri)
    parts = []
    with _tracking_errors(tracking_uri):
        for run in runs.to_dict("records"):
            for key in EVAL_METRICS:
                if pd.isna(run[key]):
                    continue  # the run never logged it: no history to fetch
                history = client.get_metric_history(run["run_id"], key)
                _, split, metric = key.split("/")
                points = pd.DataFrame(
                    [(point.step, point.timestamp, point.value) for point in history],
                    columns=["step", "timestamp", "value"],
                )
                points = points.sort_values(["step", "timestamp"]).drop_duplicates("step", keep="last")
                tags = {
                    column: run[column] for column in ("run_id", "method", "variant", "env", "suite", "seed", "budget")
                }
                parts.append(points.drop(columns="timestamp").assign(**tags, split=split, metric=metric))
    if not parts:
        return pd.DataFrame(columns=list(CURVE_COLUMNS))
    return pd.concat(parts, ignore_index=True)[list(CURVE_COLUMNS)]


def final_over_last(runs: pd.DataFrame, curves: pd.DataFrame, k: int) -> pd.DataFrame:
    """``runs`` with each ``EVAL_METRICS`` value replaced by the mean of that run's last ``k`` logged values
    (by env step) in ``curves`` (``CURVE_COLUMNS`` of the same runs): a final score less at the mercy of one
    evaluation's draw of exploration episodes. A run with fewer evaluations averages all it has; a metric
    it never logged stays NaN. ``k=1`` is the last value, as the runs frame already holds."""
    if k < 1:
        raise ReportInputError(f"the final window must be at least 1 evaluation, not {k}")
    out = runs.copy()
    if k == 1 or curves.empty:
        return out
    last = curves.sort_values("step").groupby(["run_id", "split", "metric"])["value"].apply(lambda v: v.tail(k).mean())
    for key in EVAL_METRICS:
        _, split, metric = key.split("/")
        means = {run_id: value for (run_id, s, m), value in last.items() if (s, m) == (split, metric)}
        out[key] = [means.get(run_id, float("nan")) for run_id in out["run_id"]]
    return out


def filter_runs(
    frame: pd.DataFrame,
    budget: str | None = None,
    methods: Sequence[str] | None = None,
    envs: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Rows of a ``load_runs`` (or ``load_curves``) frame matching every filter given."""
    keep = pd.Series(True, index=frame.index)
    if budget is not None:
        keep &= frame["budget"] == budget
    if methods is not None:
        keep &= frame["method"].isin(methods)
    if envs is not None:
        keep &= frame["env"].isin(envs)
    return frame[keep]


def resolve_duplicates(frame: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """One run per (method, variant, env, seed) cell where the duplicates are the same
    configuration: among runs with the same ``config_hash`` in a cell (a ``--fresh`` rerun,
    the same run in two experiments), the latest FINISHED one is kept (FINISHED before any
    other status, then the latest end time, then start time). Returns the frame and one note
    per resolved cell. Runs of different configurations in one cell (two budgets, other
    ``--set`` values) stay: they are a real ambiguity, refused by ``stats.require_unique_cells``.
    Runs without a config hash never count as duplicates of each other.
    """
    if frame.empty:
        return frame, []
    hashes = frame["config_hash"].fillna(frame["run_id"])  # no hash: a group of its own
    order = frame.assign(
        _hash=hashes,
        _finished=frame["status"] == "FINISHED",
        _end=frame["end_time"].fillna(-1),
        _start=frame["start_time"].fillna(-1),
    ).sort_values(["_finished", "_end", "_start", "run_id"], ascending=False)
    keys = ["method", "variant", "env", "seed", "_hash"]
    kept = order.drop_duplicates(keys, keep="first")
    notes = []
    for key, group in order.groupby(keys, sort=True):
        if len(group) > 1:
            method, variant, env, seed, config_hash = key
            chosen = group.iloc[0]
            notes.append(
                f"{len(group)} runs of {method}/{variant}/{env}/seed {seed} with config {config_hash}: "
                f"using the latest FINISHED, {chosen['run_id']} ({chosen['experiment']})"
            )
    kept = kept.drop(columns=["_hash", "_finished", "_end", "_start"])
    return kept.sort_values(["method", "variant", "env", "seed", "budget"], ignore_index=True), notes


def download_artifact(tracking_uri: str, run_id: str, artifact_path: str, dst_dir: Path) -> Path | None:
    """Download one run artifact into ``dst_dir``; None if the run has no such artifact."""
    client = connect(tracking_uri)
    with _tracking_errors(tracking_uri):
        parent = str(Path(artifact_path).parent)
        listed = {info.path for info in client.list_artifacts(run_id, None if parent == "." else parent)}
        if artifact_path not in listed:
            return None
        return Path(client.download_artifacts(run_id, artifact_path, str(dst_dir)))
