"""recon.stats against scipy (Wilcoxon, bootstrap) and analytic cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from recon.stats import (
    bootstrap_mean_ci,
    compare_planners,
    higher_is_better,
    metric_value,
    wilcoxon_signed_rank,
)


@pytest.mark.parametrize("n", [1, 3, 6, 11, 19, 30])
def test_wilcoxon_exact_matches_scipy(n):
    rng = np.random.default_rng(n)
    d = rng.normal(0.3, 1.0, n)
    stat, p = wilcoxon_signed_rank(d)
    ref = sps.wilcoxon(d, zero_method="wilcox", method="exact")
    assert stat == pytest.approx(ref.statistic)
    assert p == pytest.approx(ref.pvalue, rel=1e-9)


def test_wilcoxon_with_ties_and_zeros_matches_scipy_normal_approximation():
    d = np.array([0.0, 1.0, -1.0, 2.0, 2.0, 2.0, 3.0, -0.5, 4.0, 0.0, 5.0, 5.0])
    stat, p = wilcoxon_signed_rank(d)
    ref = sps.wilcoxon(d, zero_method="wilcox", method="approx", correction=False)
    assert stat == pytest.approx(ref.statistic)
    assert p == pytest.approx(ref.pvalue, rel=1e-9)


def test_wilcoxon_analytic_cases():
    # all 5 differences positive: T- = 0, exact two-sided p = 2 / 2^5
    assert wilcoxon_signed_rank([1.0, 2.0, 3.0, 4.0, 5.0]) == (0.0, pytest.approx(2 / 32))
    assert wilcoxon_signed_rank([0.0, 0.0]) == (0.0, 1.0)
    with pytest.raises(ValueError, match="differences"):
        wilcoxon_signed_rank([1.0, np.nan])


def test_bootstrap_interval_of_a_constant_is_the_constant():
    assert bootstrap_mean_ci([0.25] * 7) == (pytest.approx(0.25), pytest.approx(0.25))


def test_bootstrap_interval_matches_the_normal_theory_and_scipy_on_a_large_sample():
    x = np.random.default_rng(3).normal(1.0, 2.0, 400)
    low, high = bootstrap_mean_ci(x, n_resamples=20000)
    se = x.std(ddof=1) / np.sqrt(len(x))
    assert low == pytest.approx(x.mean() - 1.96 * se, abs=0.1 * se)
    assert high == pytest.approx(x.mean() + 1.96 * se, abs=0.1 * se)
    ref = sps.bootstrap((x,), np.mean, method="percentile", n_resamples=20000,
                        random_state=1).confidence_interval
    assert (low, high) == (pytest.approx(ref.low, abs=0.1 * se),
                           pytest.approx(ref.high, abs=0.1 * se))


@pytest.mark.parametrize("bad", [[], [1.0, np.inf]])
def test_bootstrap_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="values"):
        bootstrap_mean_ci(bad)


def _rows(values_a, values_b, metric="fscore_5mm"):
    rows = []
    for planner, values in (("a", values_a), ("b", values_b)):
        for seed, v in enumerate(values):
            if isinstance(v, str):  # a failure in the named stage
                rows.append({"object": "o", "planner": planner, "seed": seed,
                             "success": False, "failed_stage": v, metric: None})
            else:
                rows.append({"object": "o", "planner": planner, "seed": seed,
                             "success": True, metric: v})
    return rows


def test_verdicts_follow_the_interval_and_the_metric_direction():
    a, b = [0.9, 0.92, 0.88, 0.91, 0.93], [0.8, 0.81, 0.79, 0.82, 0.8]
    (win,) = compare_planners(_rows(a, b), "a", "b", "fscore_5mm", ["o"])
    assert win.verdict == "win" and win.n == 5 and win.ci_low > 0
    assert win.mean_difference == pytest.approx(np.mean(a) - np.mean(b))
    (loss,) = compare_planners(_rows(b, a), "a", "b", "fscore_5mm", ["o"])
    assert loss.verdict == "loss"
    # a distance: lower is better, so the same numbers are a loss for a
    (dist,) = compare_planners(_rows(a, b, "chamfer_mm"), "a", "b", "chamfer_mm", ["o"])
    assert dist.verdict == "loss"
    noisy = [0.9, 0.7, 0.95, 0.6, 0.85]
    (tie,) = compare_planners(_rows(noisy, noisy[::-1]), "a", "b", "fscore_5mm", ["o"])
    assert tie.verdict == "tie" and tie.ci_low < 0 < tie.ci_high


def test_failures_score_zero_only_when_the_planner_is_responsible():
    assert higher_is_better("aligned_fscore_5mm") and not higher_is_better("hausdorff_mean_mm")
    failed_plan = {"success": False, "failed_stage": "execution"}
    failed_grasp = {"success": False, "failed_stage": "grasp"}
    assert metric_value(failed_plan, "fscore_5mm") == 0.0
    assert metric_value(failed_plan, "hausdorff_mean_mm") is None
    assert metric_value(failed_grasp, "fscore_5mm") is None
    a = [0.9, "execution", 0.9, "grasp"]
    b = [0.8, 0.8, 0.8, "grasp"]
    (c,) = compare_planners(_rows(a, b), "a", "b", "fscore_5mm", ["o"])
    assert c.n == 3  # the grasp failure drops its pair, the execution failure counts as 0
    assert c.mean_difference == pytest.approx((0.1 - 0.8 + 0.1) / 3)
    assert c.verdict == "too few"  # 3 pairs: no verdict
    (none,) = compare_planners(_rows(a, b), "a", "b", "fscore_5mm", ["other"])
    assert none.verdict == "n/a" and none.n == 0


def test_report_writes_the_paired_statistics(tmp_path):
    import csv

    from recon.report import write_report

    rng = np.random.default_rng(0)
    rows = []
    for obj, gain in (("o1", 0.1), ("o2", 0.0), ("o3", -0.1)):
        for seed in range(5):
            base = 0.8 + 0.01 * rng.normal()
            for planner, v in (("recon-aware", base + gain), ("direct", base)):
                rows.append({"object": obj, "planner": planner, "seed": seed, "success": True,
                             "world": "realistic", "fscore_5mm": v,
                             "aligned_fscore_5mm": v, "hausdorff_mean_mm": 2.0 - v})
    outputs = write_report(rows, tmp_path)
    with outputs["statistics_csv"].open() as fh:
        table = [r for r in csv.DictReader(fh) if r["metric"] == "fscore_5mm"]
    assert [r["verdict"] for r in table] == ["win", "tie", "loss"]
    text = outputs["summary_md"].read_text()
    assert "1 / 1 / 1" in text and "realistic" in text


def test_comparison_puts_the_sweeps_side_by_side(tmp_path):
    from recon.report import write_comparison

    rng = np.random.default_rng(1)

    def sweep(gain, world, version):
        rows = []
        for k, obj in enumerate(("o1", "o2", "o3", "o4")):
            for seed in range(5):
                base = 0.8 + 0.01 * rng.normal()
                # no two objects' mean differences tie: the exact test applies
                for planner, v in (("recon-aware", base + gain * (1 + 0.1 * k)),
                                   ("direct", base)):
                    rows.append({"object": obj, "planner": planner, "seed": seed,
                                 "success": True, "world": world, "code_version": version,
                                 "fscore_5mm": v, "aligned_fscore_5mm": v,
                                 "hausdorff_mean_mm": 2.0 - v})
        return rows

    path = write_comparison({"realistic": sweep(0.1, "realistic", "v1"),
                             "ideal": sweep(-0.1, "ideal", "v1")}, tmp_path)
    text = path.read_text()
    assert "All runs from one code version." in text
    assert "world: realistic" in text and "world: ideal" in text
    fscore = text[text.index("## fscore_5mm"):text.index("## aligned_fscore_5mm")]
    # wins everywhere in one world, losses everywhere in the other; 4 objects all one way
    # give the exact two-sided Wilcoxon p = 2 / 2^4
    assert "| direct | 4 / 0 / 0, p = 0.125 | 0 / 0 / 4, p = 0.125 |" in fscore
    medians = next(line for line in fscore.splitlines() if line.startswith("| recon-aware |"))
    real, ideal = (float(x) for x in medians.strip("|").split("|")[1:])
    assert real == pytest.approx(0.915, abs=0.01) and ideal == pytest.approx(0.685, abs=0.01)
    # lower is better for the Hausdorff distance: the same runs win there too
    haus = text[text.index("## hausdorff_mean_mm"):]
    assert "| direct | 4 / 0 / 0" in haus
    mixed = write_comparison({"a": sweep(0.1, "realistic", "v1"),
                              "b": sweep(0.1, "realistic", "v2")}, tmp_path).read_text()
    assert "**The runs come from 2 code versions.**" in mixed
    two_seeds = [r for r in sweep(0.1, "realistic", "v1") if r["seed"] < 2]
    few = write_comparison({"a": two_seeds}, tmp_path).read_text()
    assert "| direct | 0 / 0 / 0 (4 too few seeds)" in few  # no verdict below 4 seeds
    with pytest.raises(ValueError, match="`sweeps`: no runs in b"):
        write_comparison({"a": sweep(0.1, "realistic", "v1"), "b": []}, tmp_path)
