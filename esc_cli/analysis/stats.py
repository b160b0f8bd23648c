"""Interval estimates over seeds, the way rliable recommends (Agarwal et al., NeurIPS 2021),
built on SciPy: bootstrap confidence intervals (``scipy.stats.bootstrap``, BCa where it is
defined, percentile otherwise), the interquartile mean (``scipy.stats.trim_mean(x, 0.25)``),
the probability of improvement (the Mann-Whitney U over n * m) and performance profiles.

Every function takes the values of one method over its seeds; each interval draws from the
numpy generator it is given, so the caller decides the streams (one per method and
statistic, so adding another method's runs changes no number).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


def iqm(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50 % (25 % trimmed from each end)."""
    return stats.trim_mean(values, 0.25, axis=axis)


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def _iqm(x, axis=-1):
    return iqm(x, axis=axis)


STATISTICS = {"mean": _mean, "iqm": _iqm}


def interval(values: np.ndarray, statistic: str, samples: int, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray, str]:
    """The 95 % bootstrap interval of ``statistic`` ("mean" or "iqm") over seeds.

    values: (n_seeds,) or (n_seeds, k) for k statistics at once (the curve's steps).
    Returns (low, high) shaped like one row, and the method: "BCa", or "percentile" where
    BCa is not defined for some column (then that column uses the percentile interval
    from the same number of resamples). Columns whose seeds all agree, and a single seed,
    give the point itself.
    """
    values = np.asarray(values, dtype=np.float64)
    column = values.ndim == 1
    table = values[:, None] if column else values  # (n, k)
    point = STATISTICS[statistic](table, axis=0)  # (k,)
    low, high = point.copy(), point.copy()
    varies = np.ptp(table, axis=0) > 0  # (k,)
    method = "BCa"
    if table.shape[0] >= 2 and varies.any():
        data = table[:, varies]
        state = rng.bit_generator.state
        low[varies], high[varies] = _bootstrap(data, statistic, samples, rng, "BCa")
        bad = ~(np.isfinite(low) & np.isfinite(high))
        if bad.any():
            method = "percentile"
            rng.bit_generator.state = state  # the same resamples, read as percentiles
            plow, phigh = _bootstrap(data, statistic, samples, rng, "percentile")
            low[varies] = np.where(bad[varies], plow, low[varies])
            high[varies] = np.where(bad[varies], phigh, high[varies])
    if column:
        return low[0], high[0], method
    return low, high, method


def _bootstrap(data: np.ndarray, statistic: str, samples: int, rng: np.random.Generator,
               method: str) -> tuple[np.ndarray, np.ndarray]:
    with warnings.catch_warnings():  # BCa's degenerate cases come back as nan, handled above
        warnings.simplefilter("ignore")
        result = stats.bootstrap((data,), STATISTICS[statistic], n_resamples=samples,
                                 vectorized=True, axis=0, confidence_level=CONFIDENCE,
                                 method=method, rng=rng)
    ci = result.confidence_interval
    return np.atleast_1d(ci.low), np.atleast_1d(ci.high)


def _prob_improvement(x, y, axis=-1):
    """P(X > Y) + P(X = Y) / 2 over all pairs, along ``axis`` (SciPy's vectorised form)."""
    x, y = np.moveaxis(x, axis, -1), np.moveaxis(y, axis, -1)
    greater = (x[..., :, None] > y[..., None, :]).mean(axis=(-2, -1))
    ties = (x[..., :, None] == y[..., None, :]).mean(axis=(-2, -1))
    return greater + 0.5 * ties


def prob_improvement(x: np.ndarray, y: np.ndarray, samples: int, rng: np.random.Generator
                     ) -> dict:
    """P(a seed of X beats a seed of Y): the Mann-Whitney U of X against Y over n * m, with
    the two-sample bootstrap interval (each method's seeds resampled on their own)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    u = stats.mannwhitneyu(x, y, alternative="two-sided").statistic
    value = float(u / (len(x) * len(y)))
    if len(x) < 2 or len(y) < 2 or (np.ptp(x) == 0 and np.ptp(y) == 0):
        return {"value": value, "ci_low": value, "ci_high": value, "method": "point"}
    state = rng.bit_generator.state
    method = "BCa"
    for method in ("BCa", "percentile"):
        rng.bit_generator.state = state
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ci = stats.bootstrap((x, y), _prob_improvement, n_resamples=samples,
                                 vectorized=True, confidence_level=CONFIDENCE, method=method,
                                 rng=rng).confidence_interval
        if np.isfinite(ci.low) and np.isfinite(ci.high):
            break
    return {"value": value, "ci_low": float(ci.low), "ci_high": float(ci.high),
            "method": method}


def performance_profile(values: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The fraction of seeds whose score is >= tau, for each tau: (len(taus),)."""
    values = np.asarray(values, np.float64)
    return (values[None, :] >= np.asarray(taus)[:, None]).mean(axis=1)


def binomial_se(success: np.ndarray, episodes: int) -> float:
    """The mean over seeds of one seed's binomial standard error sqrt(p (1 - p) / K) at one
    evaluation of K episodes: the noise inside each curve point."""
    p = np.asarray(success, np.float64)
    return float(np.sqrt(p * (1 - p) / episodes).mean())


REACH_P = 0.9  # P(reach) at which "reaches the baseline's final in half its steps" counts
TIE = 1e-9  # a resampled mean this close to the target reaches it (means of k / episodes)


def p_reach(arm: np.ndarray, base: np.ndarray, steps: np.ndarray, samples: int,
            rng: np.random.Generator, by: float | None = None) -> float:
    """P(reach): over bootstrap resamples of both methods' seeds (each drawn with replacement,
    independently), the share in which the arm's mean curve reaches the base's mean final
    success at some evaluation step <= ``by`` (default: half the last step).

    ``arm`` (n, E) and ``base`` (m, E) are per-seed success curves at ``steps`` (E,)."""
    arm, base = np.asarray(arm, np.float64), np.asarray(base, np.float64)
    steps = np.asarray(steps)
    by = steps[-1] / 2 if by is None else by
    early = steps <= by
    if not early.any():
        return 0.0
    pick_arm = rng.integers(0, len(arm), (samples, len(arm)))
    pick_base = rng.integers(0, len(base), (samples, len(base)))
    curves = arm[:, early][pick_arm].mean(axis=1)  # (samples, E_early)
    target = base[:, -1][pick_base].mean(axis=1)  # (samples,)
    return float((curves >= target[:, None] - TIE).any(axis=1).mean())


def ratio_of_means(arm: np.ndarray, base: np.ndarray, samples: int, rng: np.random.Generator
                   ) -> dict:
    """mean(arm) / mean(base) over seeds (an arm's AUC relative to the baseline's), with the
    95 % percentile interval over bootstrap resamples of both methods' seeds (each drawn
    with replacement, independently); a resample whose base mean is 0 is left out."""
    arm, base = np.asarray(arm, np.float64), np.asarray(base, np.float64)
    if base.mean() == 0:
        return {"value": None, "ci_low": None, "ci_high": None}
    value = float(arm.mean() / base.mean())
    num = arm[rng.integers(0, len(arm), (samples, len(arm)))].mean(axis=1)
    den = base[rng.integers(0, len(base), (samples, len(base)))].mean(axis=1)
    ratios = num[den > 0] / den[den > 0]
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(ratios, [tail, 100 - tail])
    return {"value": value, "ci_low": float(low), "ci_high": float(high)}
