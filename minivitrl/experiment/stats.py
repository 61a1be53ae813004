"""Aggregate scores the way rliable does (Agarwal et al. 2021), on numpy/scipy (lesson 08).

Scores are arrays of shape (runs, tasks): one column per task, one row per seed.
- `iqm`: the interquartile mean, the mean of the middle 50 % of all runs x tasks
  (a 25 %-trimmed mean): robust to one outlier run, less noisy than the median.
- `stratified_bootstrap`: 95 % percentile intervals from resampling runs with
  replacement *within each task* (tasks are fixed; only the seeds are random).
- `probability_of_improvement`: P(X > Y), a run of X beating a run of Y on the same task
  (ties count half: the Mann-Whitney U statistic / (n m)), averaged over tasks; its
  interval resamples X and Y independently, each stratified by task.
rliable itself does not install with pandas 3 (docs/pitfalls.md).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import trim_mean

from ..errors import ConfigError


def normalize(scores, low, high):
    """Min-max normalisation: `low` -> 0, `high` -> 1 (per task: broadcast over runs)."""
    return (np.asarray(scores, float) - low) / (np.asarray(high, float) - low)


def iqm(scores, axis=None):
    """Interquartile mean of all values (axis=None) or along `axis`."""
    return trim_mean(scores, 0.25, axis=axis)


def _resample(scores: np.ndarray, reps: int, rng) -> np.ndarray:
    """(reps, runs, tasks): each task's column resampled with replacement, on its own."""
    runs, tasks = scores.shape
    idx = rng.integers(0, runs, size=(reps, runs, tasks))
    return scores[idx, np.arange(tasks)]


def _interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.percentile(samples, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def stratified_bootstrap(scores, statistic=iqm, reps: int = 50_000, level: float = 0.95,
                         seed: int = 0) -> tuple[float, float, float]:
    """(point estimate, low, high) of `statistic` over a (runs, tasks) array.

    `statistic(x, axis)` must reduce the last two axes of x; with the same seed the
    interval is the same number every time."""
    scores = np.asarray(scores, float)
    samples = statistic(_resample(scores, reps, np.random.default_rng(seed)).reshape(reps, -1), axis=1)
    return (float(statistic(scores.ravel(), axis=None)), *_interval(samples, level))


def _poi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 per task, averaged over tasks; x, y: (..., runs, tasks)."""
    diff = x[..., :, None, :] - y[..., None, :, :]            # (..., n, m, tasks)
    per_task = ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(-3, -2))
    return per_task.mean(axis=-1)


def probability_of_improvement(x, y, reps: int = 50_000, level: float = 0.95,
                               seed: int = 0) -> tuple[float, float, float]:
    """(P(X > Y), low, high) for (runs, tasks) arrays with the same tasks."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.shape[1] != y.shape[1]:
        raise ConfigError(f"X has {x.shape[1]} tasks and Y {y.shape[1]}; both need the same tasks")
    rng = np.random.default_rng(seed)
    chunks = [min(5_000, reps - i) for i in range(0, reps, 5_000)]  # bounded memory
    samples = np.concatenate([_poi(_resample(x, k, rng), _resample(y, k, rng)) for k in chunks])
    return (float(_poi(x, y)), *_interval(samples, level))


def separable_by_chance(runs: int, tasks: int, level: float = 0.95) -> bool:
    """True when `runs` seeds on `tasks` tasks are too few for any interval to mean much.

    A percentile bootstrap cannot show more spread than the runs it resamples: two runs of
    X that both beat two of Y give the interval [1, 1]. Yet with no real difference, runs
    of X and Y separate completely on one task with probability 1 / C(2n, n) (1/6 for
    n = 2), on every task with that to the power `tasks`. While that is above (1 - level)/2,
    a separation is no evidence, so a comparison there is "cannot decide"."""
    return math.comb(2 * runs, runs) ** -tasks >= (1 - level) / 2
