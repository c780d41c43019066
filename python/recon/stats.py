"""Paired statistics of a sweep: bootstrap confidence intervals and Wilcoxon signed-rank tests.

The comparison of two planners is paired: the same seed gives both the same scene, the same
first view and the same grasp, so per object the difference ``a - b`` of a metric is taken
seed by seed. A planner *wins* on an object only where the 95 % bootstrap confidence interval
of the mean difference excludes zero in its favour; an interval containing zero is a *tie*.
Across objects the per-object mean differences are tested with the two-sided Wilcoxon
signed-rank test (exact null distribution for up to 50 non-zero differences without ties,
the normal approximation with tie correction otherwise), as ``scipy.stats.wilcoxon`` does
with ``zero_method="wilcox"``.

Failed runs: a run that failed in a stage the planner is responsible for (``transition_plan``
and later) scores 0 on F-scores, completeness and precision/recall (nothing usable was
reconstructed); a run that failed earlier (scene, first view, grasp), which with the same
seed fails for every planner alike, drops the pair. Distances (Hausdorff, Chamfer) have no
value for a failed run, so such pairs are dropped for them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from recon.validation import invalid

__all__ = [
    "MIN_PAIRS",
    "PLANNER_STAGES",
    "PairedComparison",
    "bootstrap_mean_ci",
    "compare_planners",
    "higher_is_better",
    "metric_value",
    "wilcoxon_signed_rank",
]

#: Fewest pairs for a verdict: a percentile bootstrap of 3 values has 10 distinct resamples
#: and an interval far narrower than 95 % coverage needs, so fewer pairs are "too few".
MIN_PAIRS = 4

#: Stages whose failure is the planner's doing (a failed run scores 0 on bounded metrics).
PLANNER_STAGES = ("transition_plan", "execution", "fusion", "meshing", "evaluation")


def higher_is_better(metric: str) -> bool:
    """F-scores, precision, recall and completeness: higher is better; distances: lower."""
    name = metric.removeprefix("aligned_").removeprefix("closed_")
    return name.startswith(("fscore_", "precision_", "recall_", "completeness"))


def metric_value(row: dict[str, Any], metric: str) -> float | None:
    """The value of ``metric`` in a run's metrics, following the failure rule of this module;
    None where the run does not count."""
    if row.get("success"):
        v = row.get(metric)
        if isinstance(v, bool) or v is None:
            return None
        try:
            value = float(v)
        except (TypeError, ValueError):
            return None
        return value if math.isfinite(value) else None
    if row.get("failed_stage") in PLANNER_STAGES and higher_is_better(metric):
        return 0.0
    return None


def bootstrap_mean_ci(values: Sequence[float] | np.ndarray, confidence: float = 0.95,
                      n_resamples: int = 10000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean.

    Parameters
    ----------
    values : (n,) finite floats, n >= 1
    confidence : in (0, 1)
    n_resamples : >= 100
    seed : seed of the resampling (the interval is reproducible)

    Returns
    -------
    (low, high) : the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the
    resampled means (one value: both equal it)
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0:
        raise invalid("values", f"must be a non-empty 1-d sequence, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise invalid("values", "contains NaN or infinity")
    if not 0.0 < confidence < 1.0:
        raise invalid("confidence", f"must lie in (0, 1), got {confidence}")
    if int(n_resamples) < 100:
        raise invalid("n_resamples", f"must be at least 100, got {n_resamples}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), size=(int(n_resamples), len(x)))
    means = x[idx].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return float(low), float(high)


def _exact_signed_rank_pvalue(t_plus: float, n: int) -> float:
    """Two-sided exact p-value of the signed-rank statistic (integer ranks 1..n, no ties)."""
    total = n * (n + 1) // 2
    counts = np.zeros(total + 1, dtype=np.float64)
    counts[0] = 1.0
    for rank in range(1, n + 1):  # number of subsets of {1..rank} with each sum
        counts[rank:] = counts[rank:] + counts[:-rank].copy()
    cdf = np.cumsum(counts) / 2.0**n
    t = int(round(min(t_plus, total - t_plus)))
    return float(min(1.0, 2.0 * cdf[t]))


def wilcoxon_signed_rank(differences: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Two-sided Wilcoxon signed-rank test of paired differences against a zero median.

    Zeros are dropped (Wilcoxon's rule); ranks of tied magnitudes are averaged.

    Returns
    -------
    (statistic, p_value) : ``statistic`` = min(T+, T-), as scipy reports it; ``p_value`` = 1
    when no non-zero difference is left
    """
    d = np.asarray(differences, dtype=np.float64)
    if d.ndim != 1:
        raise invalid("differences", f"must be 1-d, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise invalid("differences", "contains NaN or infinity")
    d = d[d != 0.0]
    n = len(d)
    if n == 0:
        return 0.0, 1.0
    magnitude = np.abs(d)
    order = np.argsort(magnitude, kind="mergesort")
    ranks = np.empty(n, dtype=np.float64)
    ranks[order] = np.arange(1, n + 1, dtype=np.float64)
    _, inverse, counts = np.unique(magnitude, return_inverse=True, return_counts=True)
    if np.any(counts > 1):  # average ranks of ties
        sums = np.bincount(inverse, weights=ranks)
        ranks = (sums / counts)[inverse]
    t_plus = float(ranks[d > 0].sum())
    t_minus = float(ranks[d < 0].sum())
    statistic = min(t_plus, t_minus)
    if n <= 50 and not np.any(counts > 1):
        return statistic, _exact_signed_rank_pvalue(t_plus, n)
    mean = n * (n + 1) / 4.0
    var = n * (n + 1) * (2 * n + 1) / 24.0 - float(np.sum(counts**3 - counts)) / 48.0
    if var <= 0.0:
        return statistic, 1.0
    z = (statistic - mean) / math.sqrt(var)
    return statistic, float(min(1.0, math.erfc(abs(z) / math.sqrt(2.0))))


@dataclass(frozen=True)
class PairedComparison:
    """``planner`` against ``baseline`` on one object and metric, paired by seed.

    Attributes
    ----------
    n : number of seeds where both runs count (see the module's failure rule)
    mean_difference : mean of ``planner - baseline`` (None for n = 0)
    ci_low, ci_high : 95 % percentile bootstrap interval of it
    verdict : "win" / "tie" / "loss" for ``planner``; "too few" for n < MIN_PAIRS (the
        interval is still given for n >= 1); "n/a" for n = 0
    """

    object: str
    planner: str
    baseline: str
    metric: str
    n: int
    mean_difference: float | None
    ci_low: float | None
    ci_high: float | None
    verdict: str


def _paired(rows: Sequence[dict[str, Any]], obj: str, planner: str, baseline: str,
            metric: str) -> np.ndarray:
    by_seed: dict[str, dict[int, float]] = {planner: {}, baseline: {}}
    for r in rows:
        if r.get("object") == obj and r.get("planner") in by_seed:
            value = metric_value(r, metric)
            if value is not None:
                by_seed[str(r["planner"])][int(r["seed"])] = value
    seeds = sorted(set(by_seed[planner]) & set(by_seed[baseline]))
    return np.array([by_seed[planner][s] - by_seed[baseline][s] for s in seeds])


def compare_planners(rows: Sequence[dict[str, Any]], planner: str, baseline: str,
                     metric: str, objects: Sequence[str], confidence: float = 0.95,
                     ) -> list[PairedComparison]:
    """Per object, the paired comparison of ``planner`` against ``baseline`` on ``metric``."""
    sign = 1.0 if higher_is_better(metric) else -1.0
    out = []
    for obj in objects:
        diffs = _paired(rows, obj, planner, baseline, metric)
        if len(diffs) == 0:
            out.append(PairedComparison(obj, planner, baseline, metric, 0, None, None, None,
                                        "n/a"))
            continue
        low, high = bootstrap_mean_ci(diffs, confidence)
        if len(diffs) < MIN_PAIRS:
            verdict = "too few"
        elif sign * low > 0 and sign * high > 0:
            verdict = "win"
        elif sign * low < 0 and sign * high < 0:
            verdict = "loss"
        else:
            verdict = "tie"
        out.append(PairedComparison(obj, planner, baseline, metric, len(diffs),
                                    float(diffs.mean()), low, high, verdict))
    return out
