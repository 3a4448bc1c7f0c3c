"""The statistics of the learning benchmarks (compare, coral-learning, learning), in one
place: the interquartile mean, the sample standard deviation, 95 % stratified bootstrap
confidence intervals, the probability of improvement and performance profiles, as defined
by Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice" (the `rliable`
library), computed with scipy and numpy.

Conventions (rliable's):
- a score set is one array per task ("stratum") of per-run scores; tasks may have
  different numbers of runs;
- IQM = scipy.stats.trim_mean(scores, 0.25): the mean of the middle 50 % of runs (with
  fewer than 4 runs nothing is trimmed and it is the plain mean);
- stratified bootstrap: each task's runs are resampled with replacement, independently of
  the other tasks' (scipy.stats.bootstrap with one sample per task, which resamples each
  sample on its own); percentile intervals, as rliable's default;
- probability of improvement P(X > Y) on a task = Mann–Whitney U / (n·m), ties counting
  one half; over several tasks, the mean of the per-task values;
- performance profile at τ = the fraction of runs with score > τ, per task, averaged over
  tasks (rliable's score distribution).
A task with fewer than 2 runs has no interval: its bounds are NaN.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import scipy.stats

CONFIDENCE = 0.95
RESAMPLES = 2000
SEED = 0


def iqm(scores, axis=None):
    """Interquartile mean (25 % trimmed mean) of `scores` along `axis` (all, by default)."""
    return scipy.stats.trim_mean(np.asarray(scores, dtype=float), 0.25, axis=axis)


def sample_sd(values) -> float:
    """Sample standard deviation (ddof = 1); NaN for fewer than 2 values."""
    values = np.asarray(values, dtype=float)
    return float(np.std(values, ddof=1)) if values.size > 1 else math.nan


def _strata(scores) -> list[np.ndarray]:
    """One 1-D array per task from an array (one task) or a sequence of arrays."""
    if isinstance(scores, np.ndarray) and scores.ndim == 1:
        return [scores.astype(float)]
    if len(scores) > 0 and np.ndim(scores[0]) == 0:
        return [np.asarray(scores, dtype=float)]
    return [np.asarray(s, dtype=float) for s in scores]


def stratified_bootstrap(statistic: Callable, strata: Sequence[np.ndarray], *, axis: int = -1,
                         resamples: int = RESAMPLES, seed: int = SEED):
    """(point, low, high): `statistic(*strata, axis=...)` on the data and its 95 % percentile
    interval over stratified bootstrap resamples. `statistic` must be vectorised (take
    `axis`, the axis of runs) and may return an array (its leading axes are kept)."""
    strata = [np.asarray(s, dtype=float) for s in strata]
    point = statistic(*strata, axis=axis)
    if any(s.shape[axis] < 2 for s in strata):
        nan = np.full(np.shape(point), math.nan)
        return point, nan if nan.ndim else math.nan, nan if nan.ndim else math.nan
    result = scipy.stats.bootstrap(tuple(strata), statistic, n_resamples=resamples, axis=axis, vectorized=True,
                                   paired=False, confidence_level=CONFIDENCE, method="percentile",
                                   random_state=np.random.default_rng(seed))
    return point, result.confidence_interval.low, result.confidence_interval.high


def iqm_ci(scores, **kw) -> tuple[float, float, float]:
    """IQM over all runs of all tasks (a flat array is one task), with its stratified
    bootstrap 95 % interval: (point, low, high)."""
    strata = _strata(scores)

    def statistic(*xs, axis=-1):
        return iqm(np.concatenate(xs, axis=axis), axis=axis)

    point, low, high = stratified_bootstrap(statistic, strata, **kw)
    return float(point), float(low), float(high)


def iqm_curve_ci(runs_by_grid, **kw):
    """Per grid point: IQM over runs and its bootstrap 95 % interval, for an array of shape
    (runs, grid points). Returns three arrays of length `grid points`."""
    data = np.asarray(runs_by_grid, dtype=float)
    return stratified_bootstrap(lambda x, axis=0: iqm(x, axis=axis), [data], axis=0, **kw)


def _improvement(x, y):
    """P(X > Y) + ½ P(X = Y) over the last axes of x (…, n) and y (…, m)."""
    a, b = x[..., :, None], y[..., None, :]
    return ((a > b) + 0.5 * (a == b)).mean(axis=(-1, -2))


def probability_of_improvement(x_by_task, y_by_task) -> float:
    """P(X > Y): per task the Mann–Whitney U statistic of X against Y over n·m, averaged
    over tasks. x_by_task, y_by_task: one array of run scores per task (same order)."""
    xs, ys = _strata(x_by_task), _strata(y_by_task)
    values = [scipy.stats.mannwhitneyu(x, y).statistic / (len(x) * len(y)) for x, y in zip(xs, ys, strict=True)]
    return float(np.mean(values))


def probability_of_improvement_ci(x_by_task, y_by_task, **kw) -> tuple[float, float, float]:
    """P(X > Y) with its stratified bootstrap 95 % interval (each agent's runs of each task
    resampled independently): (point, low, high)."""
    xs, ys = _strata(x_by_task), _strata(y_by_task)
    strata = [s for pair in zip(xs, ys, strict=True) for s in pair]

    def statistic(*samples, axis=-1):
        samples = [np.moveaxis(s, axis, -1) for s in samples]
        return np.mean([_improvement(samples[i], samples[i + 1]) for i in range(0, len(samples), 2)], axis=0)

    _, low, high = stratified_bootstrap(statistic, strata, **kw)
    return probability_of_improvement(xs, ys), float(low), float(high)


def performance_profile(scores_by_task, taus, **kw):
    """Fraction of runs with (normalised) score > τ for each τ, per task averaged over
    tasks, with stratified bootstrap 95 % bands: three arrays of len(taus)."""
    taus = np.asarray(taus, dtype=float)
    strata = _strata(scores_by_task)

    def statistic(*xs, axis=-1):
        xs = [np.moveaxis(x, axis, -1) for x in xs]
        return np.mean([(x[None, ..., :] > taus.reshape((-1,) + (1,) * x.ndim)).mean(-1) for x in xs], axis=0)

    return stratified_bootstrap(statistic, strata, **kw)


def fmt_ci(point: float, low: float, high: float, digits: int = 1) -> str:
    """'point [low, high]', or 'point' alone where the interval is undefined."""
    if math.isnan(point):
        return "-"
    if math.isnan(low) or math.isnan(high):
        return f"{point:.{digits}f}"
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
