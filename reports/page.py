"""``docs/results.md`` from the results dataset: ``python -m reports page`` (``nox -s results_page``).

Per budget: which cells have runs (the coverage), Table 1 in its blocks (and how many scored episodes one run's
success rate is a share of: `scoring_note`), the adaptation gain, the aggregates, the
L_CARD ablation where it ran, the latent-context separation scores (Fig. 6) of the embedded runs, one
learning-curve table per task (mean test score over seeds at each evaluation), each run's end-of-run hints and
the list of runs with their config hashes, commits, CPU model and times; at the end, for comparison, the paper's
own Table 1 as it reports it (`reports.paper`).
Deterministic (bootstraps seeded), so the committed page can be checked against what the committed data renders
(``tests/test_results_page.py``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from reports.collect import metric_key
from reports.hints import run_hints, scored_test_episodes
from reports.labels import (
    DEFAULT_INTERVAL,
    DEFAULT_VARIANT,
    PAPER_ENV_ORDER,
    PAPER_METHOD_ORDER,
    REFERENCE_METHODS,
    SUCCESS_SUITES,
    SUITE_LABELS,
    TABLE_BLOCKS,
    env_label,
    method_label,
    ordered,
    ordered_rows,
    score_spec,
)
from reports.paper import build_paper_table1
from reports.pipeline import ablation_markdown, aggregate_markdown, table_blocks, tsne_scores_markdown
from reports.render import MISSING, to_markdown
from reports.results import TSNE_FIELD, final_value, history
from reports.sources import RESULTS_RUN_PREFIX, ResultsSource
from reports.stats import require_unique_cells
from reports.tables import build_adaptation_gain, build_table1

BUDGET_ORDER = ("paper", "small", "smoke")
PAGE_REPS = 2000
PAGE_SEED = 0


def _demote(markdown: str, levels: int) -> str:
    """Headings one or more levels down, so a report's ``## `` sections nest under the page's."""
    return "\n".join("#" * levels + line if line.startswith("#") else line for line in markdown.splitlines())


def _blocks(runs: pd.DataFrame, build) -> str:  # noqa: ANN001 - a table builder of reports.tables
    parts = []
    for title, envs in table_blocks(runs, None):
        parts.append(f"#### {title}\n\n{to_markdown(build(runs, envs))}")
    return "\n".join(parts)


def curve_table(records: dict[str, dict], runs: pd.DataFrame, env: str) -> str:
    """Mean test score over seeds at each evaluation step of ``env``, one column per (method, variant)."""
    spec = score_spec(runs.loc[runs["env"] == env, "suite"].iloc[0])
    env_runs = runs[runs["env"] == env]
    keys = ordered_rows(zip(env_runs["method"], env_runs["variant"], strict=True), PAPER_METHOD_ORDER)
    keys = [k for k in keys if k[0] not in REFERENCE_METHODS] + [k for k in keys if k[0] in REFERENCE_METHODS]
    columns: dict[tuple[str, str], dict[int, list[float]]] = {}
    for key in keys:
        chosen = env_runs[(env_runs["method"] == key[0]) & (env_runs["variant"] == key[1])]
        points: dict[int, list[float]] = {}
        for run_id in chosen["run_id"]:
            evaluations = records[run_id]["evaluations"]
            values = evaluations["metrics"].get(metric_key("test", spec.metric), [])
            for step, value in zip(evaluations["env_steps"], values, strict=False):
                if value is not None:
                    points.setdefault(int(step), []).append(value * spec.scale)
        columns[key] = points
    steps = sorted({step for points in columns.values() for step in points})
    header = "| env steps | " + " | ".join(method_label(*key) for key in keys) + " |"
    lines = [header, "|---:|" + "---:|" * len(keys)]
    for step in steps:
        cells = []
        for key in keys:
            values = columns[key].get(step)
            cells.append(MISSING if not values else f"{sum(values) / len(values):.2f}")
        lines.append(f"| {step:,} | " + " | ".join(cells) + " |")
    counts = env_runs.groupby(["method", "variant"])["seed"].nunique()
    seeds = ", ".join(f"{method_label(*key)} {counts[key]}" for key in keys)
    return "\n".join(lines) + f"\n\nMeta-test {spec.unit} on test tasks, mean over seeds (seeds: {seeds}).\n"


def _minutes(seconds: float | None) -> str:
    return MISSING if seconds is None else f"{seconds / 60:.1f}"


def _in_page_order(runs: pd.DataFrame) -> list[dict]:
    """The runs as records, by task in the paper's order, then method, variant and seed."""
    order = {env: i for i, env in enumerate(ordered(runs["env"], PAPER_ENV_ORDER))}
    return sorted(runs.to_dict("records"), key=lambda r: (order[r["env"]], r["method"], r["variant"], r["seed"]))


def run_table(records: dict[str, dict], runs: pd.DataFrame) -> str:
    lines = [
        "| task | method | seed | config hash | commit | CPU | wall min | CPU min | final test | file |",
        "|---|---|---:|---|---|---|---:|---:|---:|---|",
    ]
    for run in _in_page_order(runs):
        record = records[run["run_id"]]
        spec = score_spec(run["suite"])
        final = run[metric_key("test", spec.metric)] * spec.scale
        shown = run["run_id"].removeprefix(RESULTS_RUN_PREFIX)
        lines.append(
            f"| {env_label(run['env'])} | {method_label(run['method'], run['variant'])} | {run['seed']} |"
            f" `{record['config_hash']}` | `{(record.get('git_sha') or 'unknown')[:10]}` |"
            f" {(record.get('host') or {}).get('cpu_model') or MISSING} | {_minutes(record.get('wall_s'))} |"
            f" {_minutes(record.get('cpu_s'))} | {final:.2f} | `{shown}` |"
        )
    return "\n".join(lines) + "\n"


def hint_table(records: dict[str, dict], runs: pd.DataFrame) -> str:
    """Each run's end-of-run hints (`reports.hints.run_hints`), read from the evaluations its record holds."""
    lines = ["| task | method | seed | hint |", "|---|---|---:|---|"]
    for run in _in_page_order(runs):
        record = records[run["run_id"]]
        last = {key: final_value(record, key) for key in record["evaluations"]["metrics"]}
        who = f"{env_label(run['env'])} | {method_label(run['method'], run['variant'])} | {run['seed']}"
        episodes = scored_test_episodes(record.get("config") or {}, run["suite"])
        for hint in run_hints(last, lambda key, record=record: history(record, key), episodes):
            lines.append(f"| {who} | {hint} |")
    if len(lines) == 2:
        return "No run gets a hint.\n"
    return "\n".join(lines) + "\n\n" + HINTS_CAPTION


HINTS_CAPTION = (
    "The one-line hints `harness run` prints at the end of a run (docs/metrics.md, Diagnostics), computed here"
    " from each record's evaluations: its curves at the evaluation steps only, so a hint that `harness run` read"
    " from every iteration can differ.\n"
)


def scoring_note(records: dict[str, dict], runs: pd.DataFrame) -> str | None:
    """What one run's test success rate is a share of, and the sampling noise that alone puts on one run's cell
    (binomial, largest at 50 %); None without success-rate runs."""
    success_runs = runs[runs["suite"].isin(SUCCESS_SUITES)]
    counts = Counter(
        scored_test_episodes(records[r].get("config") or {}, suite)
        for r, suite in zip(success_runs["run_id"], success_runs["suite"], strict=True)
    )
    if not counts:
        return None
    known = sorted(n for n in counts if n)
    if not known:
        return "The records do not say how many test episodes an evaluation scores."
    ml1 = SUITE_LABELS["metaworld-ml1"]
    if len(known) == 1:
        n = known[0]
        return (
            f"On {ml1}, each run's test success rate is the share of {n} scored meta-test episodes at that"
            " evaluation (test tasks × trials × scored episodes, from the records' configs): one episode moves a"
            f" run's rate by {100 / n:.0f} points, and its binomial standard error alone is up to"
            f" {50 / np.sqrt(n):.1f} points (at 50 %), before any difference between seeds."
        )
    spread = ", ".join(f"{n} ({counts[n]} run{'s' * (counts[n] != 1)})" for n in known)
    return (
        f"On {ml1}, a run's test success rate is the share of its scored meta-test episodes at that evaluation:"
        f" {spread}; the binomial standard error of one run's rate alone is up to 50/√N points (at 50 %)."
    )


def coverage_table(runs: pd.DataFrame) -> str:
    """The seeds each (task, method) cell has, over every task of Table 1's blocks and every method of the paper
    and the reference rows, so the page says which cells are still missing (a table shows only tasks with runs).
    Other variants (e.g. MetaCARD without L_CARD) get a column where they ran; so do tasks outside the blocks."""
    methods = [*PAPER_METHOD_ORDER, *REFERENCE_METHODS]
    pairs = set(zip(runs["method"], runs["variant"], strict=True))
    keys = ordered_rows(pairs | {(m, DEFAULT_VARIANT) for m in methods}, methods)
    present = dict(table_blocks(runs, None))  # its "Other tasks": the envs of no block
    blocks = [(title, list(envs)) for title, envs in TABLE_BLOCKS]
    blocks += [("Other tasks", present["Other tasks"])] if "Other tasks" in present else []
    seeds = runs.groupby(["env", "method", "variant"])["seed"].apply(lambda s: sorted(set(s))).to_dict()
    lines = ["| block | task | " + " | ".join(method_label(*key) for key in keys) + " |"]
    lines.append("|---|---|" + "---:|" * len(keys))
    filled = total = 0
    for title, envs in blocks:
        for env in envs:
            cells = [", ".join(map(str, seeds.get((env, *key), []))) or MISSING for key in keys]
            filled += sum(cell != MISSING for key, cell in zip(keys, cells, strict=True) if key[1] == DEFAULT_VARIANT)
            total += len(methods)
            lines.append(f"| {title} | {env_label(env)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + (
        f"\n\nThe seeds finished in each cell; {MISSING}: no run. {filled} of the {total} cells of these tasks ×"
        f" the {len(methods)} methods (default variants) have a run.\n"
    )


def latent_sections(source: ResultsSource, runs: pd.DataFrame) -> list[str]:
    """Fig. 6's numbers, one section per task with embedded runs (`TSNE_FIELD`, written by ``harness embed``):
    each method's smallest embedded seed (default variant), scored on its test tasks as ``python -m reports tsne``
    scores it, which also draws the figure."""
    records = source.records()
    embedded = runs[[records[r].get(TSNE_FIELD) is not None for r in runs["run_id"]]]
    embedded = embedded[embedded["variant"] == DEFAULT_VARIANT]
    parts = []
    for env in ordered(embedded["env"], PAPER_ENV_ORDER):
        env_runs = embedded[embedded["env"] == env]
        chosen = []
        for method in ordered(env_runs["method"], PAPER_METHOD_ORDER):
            run = env_runs[env_runs["method"] == method].sort_values("seed").iloc[0]
            chosen.append((f"{method_label(method, DEFAULT_VARIANT)} (seed {run['seed']})", run["run_id"]))
        parts += [f"#### {env_label(env)}", tsne_scores_markdown(source, env, chosen, random_state=PAGE_SEED)]
    return parts


def _budget_section(source: ResultsSource, runs: pd.DataFrame, budget: str) -> str:
    records = source.records()
    require_unique_cells(runs)
    n_runs, n_cells = len(runs), runs.groupby(["method", "variant", "env"]).ngroups
    hours = sum((records[r].get("cpu_s") or records[r].get("wall_s") or 0.0) for r in runs["run_id"]) / 3600
    parts = [
        f"## Budget `{budget}`",
        f"{n_runs} runs in {n_cells} cells (method × task), {hours:.1f} CPU hours"
        " (process CPU time where recorded, else wall time).",
        "### Coverage",
        coverage_table(runs),
        "### Table 1",
        _blocks(runs, lambda frame, envs: build_table1(frame, envs, label="tab:table1")),
        *filter(None, [scoring_note(records, runs)]),
        "### Adaptation gain",
        _blocks(runs, build_adaptation_gain),
    ]
    aggregate = aggregate_markdown(runs, None, PAPER_METHOD_ORDER, PAGE_REPS, PAGE_SEED)
    if aggregate is not None:
        parts += ["### Aggregates", _demote(aggregate, 2)]
    ablation = ablation_markdown(runs, None, PAGE_REPS, PAGE_SEED, DEFAULT_INTERVAL)
    if ablation is not None:
        parts += ["### L_CARD ablation (Fig. 7)", _demote(ablation, 2)]
    latents = latent_sections(source, runs)
    if latents:
        intro = (
            "Separation of task identity in each method's latent context (`harness embed`; `python -m reports"
            " tsne --results <dataset> --env <task>` draws the t-SNE figure from the same latents)."
        )
        parts += ["### Latent context (Fig. 6)", intro, *latents]
    parts.append("### Learning curves")
    for env in ordered(runs["env"], PAPER_ENV_ORDER):
        parts += [f"#### {env_label(env)}", curve_table(records, runs, env)]
    parts += ["### Hints", hint_table(records, runs), "### Runs", run_table(records, runs)]
    return "\n\n".join(part.strip("\n") for part in parts) + "\n"


HEADER = """<!-- Generated by `nox -s results_page` from {root}/: edit the data, not this page. -->

# Results

Every number below is rendered from the committed results dataset, `{root}/` (one JSON file per finished
run: docs/results-data.md), by `nox -s results_page`; a test fails when this page and the data disagree. The
one exception, the paper's own Table 1 at the end for comparison, comes from `reports/paper.py`.
Each run lists the config hash and commit it ran; `harness reproduce {root}/<budget>/<env>/<method>/seed<k>.json`
reruns one and compares it with the file, evaluation by evaluation. Figures: `python -m reports table --results
{root}/<budget>` writes Table 1 in LaTeX and HTML and the learning-curve, ablation and t-SNE figures.
"""


def render_page(root: Path, roots: Sequence[Path] | None = None) -> str:
    """The whole page for the dataset at ``root`` (``roots``: the folders to read, default ``[root]``)."""
    text = HEADER.format(root=root.as_posix())
    files = list(root.rglob("*.json")) if root.is_dir() else []
    if not files:
        return text + "\nNo runs in the dataset yet.\n\n" + paper_section()
    source = ResultsSource(tuple(roots or [root]))
    runs = source.runs()
    for budget in ordered(runs["budget"], BUDGET_ORDER):
        text += "\n" + _budget_section(source, runs[runs["budget"] == budget], budget)
    return text + "\n" + paper_section()


def paper_section() -> str:
    """The paper's Table 1 as it reports it (`reports.paper`), the target our ML1 block is read against."""
    return "## The paper's Table 1 (as reported)\n\n" + to_markdown(build_paper_table1())
