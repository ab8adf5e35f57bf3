"""The one-line hints a finished run gets from its metrics (docs/metrics.md, "Diagnostics").

Pure functions: `verdict` reads the last iteration's metrics, the others a metric's (env step, value) history;
`run_hints` applies them all. `harness run` prints them from the run's store, and the results page
(`reports.page`) lists them for every committed run from the evaluations its record holds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

History = Sequence[tuple[int, float]]
"""A metric's (env step, value) pairs in step order."""


def verdict(metrics: Mapping[str, float], replay_returns: History = ()) -> str | None:
    """A one-line hint when the last iteration's diagnostics look stuck, else None.

    Near-uniform: mean log π within 0.2 nats of the uniform policy's (`log_pi_above_uniform`).
    Q far from returns: for G > 1 (G the replay return), mean Q above 10 G or below G / 10. Only gross
    gaps are flagged: Q legitimately exceeds G, since the critic bootstraps through time-limit
    truncation (at γ 0.99 and 150 steps that alone is ≈ 2×), values the current policy rather than
    the older ones that collected the data, and holds the entropy bonus; measured on handle-press at
    small, Q ≈ 3–4 G while the policy improved. Where G ≤ 1 nothing is judged: a buffer that holds
    episodes run on the prior belief sits near or below 0 on a direction task while Q values the
    inferred direction (half-cheetah-dir at small, b4e4adf: MetaCARD Q 738 vs G −61, PEARL 515 vs −24,
    both learning, test return 522 and 451). Nor is "Q above 10 G" judged where ``replay_returns`` (the run's
    (env step, G) history, where known) shows G at or below 0 earlier in the run: a ratio to a mean that has
    just crossed 0 says nothing (sac half-cheetah-mass at small, 456dbde62eb730c4: G −36 → +26 as better
    episodes filled the buffer, Q 357, test return 14 → 59).
    """
    hints = []
    gap = metrics.get("diag/log_pi_above_uniform")
    if gap is not None and abs(gap) < 0.2:
        hints.append(f"policy still near-uniform (mean log π {gap:+.2f} nats from the uniform policy's)")
    q, g = metrics.get("train/q_mean"), metrics.get("diag/replay_return")
    if q is not None and g is not None and np.isfinite(g) and g > 1:
        crossed = any(value <= 0 for _, value in replay_returns)
        if (q > 10 * g and not crossed) or q < g / 10:
            hints.append(f"Q far from returns (mean Q {q:.1f} vs replayed discounted return {g:.1f})")
    return "; ".join(hints) if hints else None


def scored_test_episodes(config: Mapping[str, Any], suite_tag: str) -> int | None:
    """How many meta-test episodes one evaluation of an ML1 run scores, from its config (a results record's
    ``config``, or ``dataclasses.asdict`` of a `RunConfig`) and suite tag: test tasks (``suite.ml1_num_test_tasks``,
    capped by ``protocol.max_test_tasks``) × ``num_trials`` × ``num_scored_episodes``; its test success rate is the
    share of them that succeeded. None for another suite (the toy suites' task counts are their own) or where the
    config lacks one of them."""
    if suite_tag != "metaworld-ml1":
        return None
    suite, protocol = config.get("suite") or {}, config.get("protocol") or {}
    try:
        tasks = int(suite["ml1_num_test_tasks"])
        cap = protocol.get("max_test_tasks")
        tasks = min(tasks, int(cap)) if cap is not None else tasks
        return tasks * int(protocol["num_trials"]) * int(protocol["num_scored_episodes"])
    except (KeyError, TypeError, ValueError):
        return None


COLLAPSE_NOISE_SE = 2.0
"""With the episodes per evaluation known, `collapse_hint` also wants the fall to exceed this many binomial
standard errors. At small (10 episodes per evaluation, b4e4adf) it keeps MetaCARD plate-slide seed 0 (1.00 → 0.40,
2 SE = 0.38), PEARL plate-slide seed 0 (0.60 → 0.15, 0.35) and sac reach seed 1 (0.60 → 0.00, 0.31) and drops the
three reach runs that fell from 0.50 to 0.20-0.25 (2 SE = 0.36-0.37): 2.5 of 10 episodes, within the noise."""


def collapse_hint(history: History, episodes: int | None = None) -> str | None:
    """A one-line hint when the test-success curve rose and then fell back, else None.

    ``history`` is the run's (env step, success rate) evaluations in order. Flagged when the best
    evaluation reached at least 0.5, came before the last two, and the mean of the last two (a Table 1 cell
    reads the last, or the last two with ``--final-window 2``) is at most half of it: the run learned the task
    and lost it, which the last iteration's diagnostics alone (`verdict`) cannot show. Measured on PEARL faucet-close at
    small (3fa78f5d59acd879, docs/budgets.md): 1.0 at 45k env steps, 0.05 over the last two evaluations.
    ``episodes`` (`scored_test_episodes`), where known: the fall must also exceed `COLLAPSE_NOISE_SE` standard
    errors of the difference between one evaluation's rate and the mean of two, ``sqrt(p (1 - p) · 1.5 / n)``
    at the pooled rate p: with 10 episodes per evaluation a best of 0.5 is often luck.
    """
    if len(history) < 3:
        return None
    values = [v for _, v in history]
    best = int(np.argmax(values))
    end = float(np.mean(values[-2:]))
    if values[best] < 0.5 or best >= len(values) - 2 or end > values[best] / 2:
        return None
    if episodes:
        pooled = (values[best] + 2 * end) / 3
        if values[best] - end <= COLLAPSE_NOISE_SE * np.sqrt(pooled * (1 - pooled) * 1.5 / episodes):
            return None
    return (
        f"test success fell from {values[best]:.2f} at {history[best][0]:,} env steps to {end:.2f}"
        " over the last two evaluations (learned, then lost)"
    )


OVERESTIMATION_END_RATIO = 5.0
"""Mean Q over the replayed return G at the end of a run above which `overestimation_hint` may fire. Of the 16
finished `small` runs at b4e4adf on reach and plate-slide (sac, oracle, PEARL, MetaCARD), the 15 that did not
collapse end at 2.0-3.3 and never pass 3.8; handle-press learns at 3-4."""

OVERESTIMATION_GROWTH = 2.0
"""How many times its lowest value over the run's second half the end ratio must reach (those 15: ≤ 1.7)."""


def overestimation_hint(q: History, g: History) -> str | None:
    """A one-line hint when the critic's mean Q runs away from the returns it is fit to, else None.

    ``q``, ``g``: the run's (env step, value) of ``train/q_mean`` and ``diag/replay_return``. The ratio
    Q/G is taken at every step both were logged with G > 1; flagged when its last value is above
    `OVERESTIMATION_END_RATIO` and at least `OVERESTIMATION_GROWTH` times its minimum over the second half
    of those steps: Q keeps rising while the data's returns do not, which `verdict`'s 10× gap only sees late.
    Measured on sac reach at small, seed 1 (aba3b26921fc78de): 2.9 at 66,000 env steps, next to its best
    test success (0.6 at 67,500), then 6.3 at the end with test success 0.
    """
    returns = dict(g)
    ratios = [(step, value / returns[step]) for step, value in q if returns.get(step, 0.0) > 1.0]
    if len(ratios) < 4:
        return None
    second_half = ratios[len(ratios) // 2 :]
    low_step, low = min(second_half, key=lambda sr: sr[1])
    end = ratios[-1][1]
    if end <= OVERESTIMATION_END_RATIO or end < OVERESTIMATION_GROWTH * low:
        return None
    return (
        f"mean Q rose from {low:.1f}× the replayed discounted return at {low_step:,} env steps to {end:.1f}× at"
        " the end (critic overestimation)"
    )


UNMOVED_FRACTION = 0.8
"""`no_success_hint` calls the object unmoved while its closest approach to the target stays above this fraction of
the first evaluation's. Measured at small, b4e4adf, plate-slide-back seed 0: oracle 0.157 → 0.133 m (0.85), PEARL
0.157 → 0.157; sac, which then succeeded, 0.151 → 0.045 (0.30) after 0.151-0.157 for its first nine evaluations."""


def no_success_hint(
    success: History,
    obj_to_target: History = (),
    near_object: History = (),
) -> str | None:
    """A one-line hint when test success was 0 at every evaluation, saying how far the control got, else None.

    ``success``, ``obj_to_target``, ``near_object``: the run's (env step, value) of ``eval/test/success_rate``,
    ``eval/test/min_obj_to_target`` and ``eval/test/max_near_object`` (the last two ML1 only, absent where the
    task does not measure them). With them the hint says which stage failed: the gripper never near the object,
    the object left near its start (closest approach above `UNMOVED_FRACTION` of the first evaluation's), or
    moved but never within the success radius. Measured on oracle and PEARL plate-slide-back at small, seed 0
    (03242038b5f25f8f, b3b518f04966a418): the gripper reached the puck, which stayed where it started.
    """
    if len(success) < 2 or any(value > 0 for _, value in success):
        return None
    head = f"test success 0 at all {len(success)} evaluations"
    reached = max((value for _, value in near_object), default=None)
    if reached == 0:
        return f"{head}; the gripper never came near the object (max_near_object 0 at every evaluation)"
    if not obj_to_target:
        return head
    start = obj_to_target[0][1]
    step, closest = min(obj_to_target, key=lambda sv: sv[1])
    where = f"closest {closest:.3f} m (at {step:,} env steps), {start:.3f} m at the first evaluation"
    if start - closest < 0.001:
        where = f"never closer than the first evaluation's {start:.3f} m"
    touched = f"the gripper reached the object (max_near_object up to {reached:.2f}) but " if reached else ""
    if closest > UNMOVED_FRACTION * start:
        return f"{head}; {touched}the object stayed near its start distance from the target: {where}"
    return f"{head}; the object moved toward its target but never within the success radius: {where}"


FLAT_FRACTION = 0.1
"""`flat_return_hint` calls a return curve flat while its best evaluation rose less than this fraction of the first
evaluation's magnitude (at least `FLAT_FLOOR`) above the first. Measured at small, b4e4adf, seed 0: ant-goal sac
−552 → best −532 (0.04) and PEARL −555 → −527 (0.05), half-cheetah-dir sac 0.7 → 0.8 (0.01 of the floor), each
flat to the eye; half-cheetah-dir PEARL 15 → 486 and MetaCARD −5 → 522 learn."""

FLAT_FLOOR = 10.0
"""The magnitude `FLAT_FRACTION` applies to where the first evaluation's return is near 0 (half-cheetah-dir)."""


def flat_return_hint(returns: History) -> str | None:
    """A one-line hint when a return-scored run's test return never rose clearly above its first evaluation, else
    None. ``returns``: the run's (env step, value) of ``eval/test/return``, read where the task has no success
    rate (MuJoCo, the toys). Flagged when the best evaluation is less than `FLAT_FRACTION` of
    max(|first|, `FLAT_FLOOR`) above the first: nothing was learned at this budget that the evaluations show.
    The best of noisy evaluations is biased upward, so a flagged run is flat beyond doubt."""
    if len(returns) < 3:
        return None
    first = returns[0][1]
    step, best = max(returns, key=lambda sv: sv[1])
    if best - first >= FLAT_FRACTION * max(abs(first), FLAT_FLOOR):
        return None
    return (
        f"test return flat: {first:.1f} at the first evaluation, best {best:.1f} (at {step:,} env steps),"
        f" {returns[-1][1]:.1f} at the last"
    )


def run_hints(
    metrics: Mapping[str, float], history: Callable[[str], History], episodes: int | None = None
) -> list[str]:
    """Every hint that fires for a run: ``metrics`` its last values, ``history(key)`` a metric's history (empty
    where the run never logged it), ``episodes`` the meta-test episodes an evaluation scores, where known
    (`scored_test_episodes`)."""
    hints = [verdict(metrics, history("diag/replay_return"))]
    if "eval/test/success_rate" in metrics:
        success = history("eval/test/success_rate")
        progress = (history(f"eval/test/{k}") for k in ("min_obj_to_target", "max_near_object"))
        hints += [collapse_hint(success, episodes), no_success_hint(success, *progress)]
    elif "eval/test/return" in metrics:
        hints.append(flat_return_hint(history("eval/test/return")))
    if "train/q_mean" in metrics:
        hints.append(overestimation_hint(history("train/q_mean"), history("diag/replay_return")))
    return [hint for hint in hints if hint]
