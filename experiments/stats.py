"""Statistics over seeds for the results tables: final performance, confidence intervals and one-sided tests.

Pure numpy, scipy and rliable (no jax), so a table can be made anywhere from the run directories' files.

- Final performance of a run: the mean `adapt_return` over its last 10 evaluations (SPEC section 4).
- Over seeds: the mean with a Student-t 95% interval, and the interquartile mean (IQM) with rliable's
  stratified-bootstrap 95% interval (percentile method), from a fixed seed so that a table is reproducible.
- A against B (e.g. GLOBEX against PEARL), one-sided (H1: A > B): the paired t-test over seeds when both have
  the same seeds, with Cohen's d_z (the mean paired difference over its standard deviation) as the effect size;
  otherwise Welch's t-test, with Cohen's d_av (the difference of means over the root mean of the two variances).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
LAST_EVALUATIONS = 10
BOOTSTRAP_REPS = 5000
BOOTSTRAP_SEED = 0


@dataclasses.dataclass(frozen=True)
class Interval:
    """A point estimate over n seeds and its confidence interval; `low`/`high` are None where there is none,
    and `note` then says why."""

    estimate: float
    low: float | None
    high: float | None
    n: int
    note: str | None = None


@dataclasses.dataclass(frozen=True)
class Test:
    """A one-sided test of H1: mean(a) > mean(b). `p` and `effect` are None where the test cannot be made,
    and `note` then says why."""

    kind: str  # "paired" or "welch"
    n_a: int
    n_b: int
    difference: float  # mean(a) - mean(b); for a paired test also the mean paired difference
    statistic: float | None
    p: float | None
    effect: float | None
    effect_name: str  # "d_z" (paired) or "d_av" (Welch)
    note: str | None = None


def final_performance(returns: Sequence[float], last: int = LAST_EVALUATIONS) -> float:
    """The mean of the last `last` values of `returns` (one per evaluation, in epoch order); all of them if fewer."""
    if len(returns) == 0:
        raise ValueError("final_performance: no evaluations")
    return float(np.mean(np.asarray(returns, dtype=float)[-last:]))


def _values(values: Sequence[float]) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"expected a non-empty list of per-seed values, got shape {x.shape}")
    return x


NO_INTERVAL = "1 seed: no confidence interval"


def mean_ci(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval:
    """The mean over seeds with its Student-t interval: mean +- t_{(1+c)/2, n-1} * s / sqrt(n)."""
    x = _values(values)
    mean = float(np.mean(x))
    if x.size == 1:
        return Interval(mean, None, None, 1, NO_INTERVAL)
    half = float(stats.t.ppf((1 + confidence) / 2, x.size - 1) * np.std(x, ddof=1) / math.sqrt(x.size))
    return Interval(mean, mean - half, mean + half, int(x.size))


@contextlib.contextmanager
def _global_numpy_seed(seed: int):
    # rliable's StratifiedBootstrap draws its resampling indices with np.random.choice, from numpy's global RNG,
    # whatever random_state it is given; so the seed goes there, and the caller's global state is put back after.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def iqm_ci(values: Sequence[float], reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED,
           confidence: float = CONFIDENCE) -> Interval:
    """The interquartile mean over seeds (rliable's aggregate_iqm, the 25% trimmed mean) with rliable's
    stratified-bootstrap percentile interval (one task, so the strata are the seeds)."""
    from rliable import library, metrics  # imports arch and pandas: seconds, so only when a table needs it

    x = _values(values)
    scores = x[:, None]  # rliable's layout: [runs, tasks]
    estimate = float(metrics.aggregate_iqm(scores))
    if x.size == 1:
        return Interval(estimate, None, None, 1, NO_INTERVAL)
    with _global_numpy_seed(seed):
        _, intervals = library.get_interval_estimates(
            {"x": scores}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps,
            confidence_interval_size=confidence)
    low, high = (float(v) for v in intervals["x"][:, 0])
    return Interval(estimate, low, high, int(x.size))


def paired_test(a: Sequence[float], b: Sequence[float]) -> Test:
    """One-sided paired t-test of H1: a > b (a[i] and b[i] from the same seed), with Cohen's d_z."""
    x, y = _values(a), _values(b)
    if x.shape != y.shape:
        raise ValueError(f"paired_test: {x.size} values against {y.size}; a paired test needs one pair per seed")
    d = x - y
    diff = float(np.mean(d))
    if d.size < 2:
        return Test("paired", x.size, y.size, diff, None, None, None, "d_z", "a paired test needs 2 seeds")
    sd = float(np.std(d, ddof=1))
    if sd == 0:
        return Test("paired", x.size, y.size, diff, None, None, None, "d_z",
                    "the paired differences are all equal: no variance to test against")
    res = stats.ttest_rel(x, y, alternative="greater")
    return Test("paired", x.size, y.size, diff, float(res.statistic), float(res.pvalue), diff / sd, "d_z")


def welch_test(a: Sequence[float], b: Sequence[float]) -> Test:
    """One-sided Welch t-test of H1: mean(a) > mean(b) for unpaired seeds, with Cohen's d_av."""
    x, y = _values(a), _values(b)
    diff = float(np.mean(x) - np.mean(y))
    if x.size < 2 or y.size < 2:
        return Test("welch", x.size, y.size, diff, None, None, None, "d_av", "Welch's test needs 2 seeds on each side")
    spread = math.sqrt((np.var(x, ddof=1) + np.var(y, ddof=1)) / 2)
    if spread == 0:
        return Test("welch", x.size, y.size, diff, None, None, None, "d_av",
                    "both sides are constant: no variance to test against")
    res = stats.ttest_ind(x, y, equal_var=False, alternative="greater")
    return Test("welch", x.size, y.size, diff, float(res.statistic), float(res.pvalue), diff / spread, "d_av")


def compare(a: Mapping[int, float], b: Mapping[int, float]) -> Test:
    """A against B, each {seed: value}: paired by seed when both have the same seeds, else Welch's test."""
    if set(a) == set(b):
        seeds = sorted(a)
        return paired_test([a[s] for s in seeds], [b[s] for s in seeds])
    return welch_test(list(a.values()), list(b.values()))
