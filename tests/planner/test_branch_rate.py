"""The report's branch_rate (SPEC §3): the share of the last samples that added a branch, its
Clopper-Pearson bound, and when the paper's rule (MAXITER samples in a row adding none) would be
met at that rate."""
import numpy as np
from scipy.stats import binomtest

from lqrtree.planner.report import BuildReport


def _report(samples, added, max_iter=500):
    return BuildReport("x", "sampling", 0, samples=samples, nodes_added_at=list(added),
                       build_options={"max_iter": max_iter})


def test_the_rate_counts_the_last_window_and_its_bound_is_clopper_pearsons():
    rep = _report(2000, [10, 20, 30, 1600, 1700, 1990])      # 3 in the last 500 samples
    br = rep.branch_rate()
    assert br["window"] == 500 and br["rate"] == 3 / 500
    # the one-sided 95 % bound is the two-sided 90 % interval's upper end
    want = binomtest(3, 500).proportion_ci(0.90, method="exact").high
    assert abs(br["upper_95"] - want) < 1e-9
    assert _report(40, [5, 6]).branch_rate()["window"] == 40


def test_samples_to_converge_is_the_expected_wait_for_a_run_of_max_iter():
    rng = np.random.default_rng(0)
    p, n = 0.3, 5
    rep = _report(1000, [k for k in range(501, 1001) if k % 10 < 3], max_iter=n)   # 150 of 500
    br = rep.branch_rate()
    assert br["rate"] == p
    waits = []
    for _ in range(4000):                 # Bernoulli(p) samples until n in a row add no branch
        run = t = 0
        while run < n:
            t += 1
            run = 0 if rng.random() < p else run + 1
        waits.append(t)
    assert abs(br["samples_to_converge"] - np.mean(waits)) < 0.05 * np.mean(waits)
    # at the walker's measured rate the paper's rule is out of reach
    assert _report(745, range(300, 745, 7)).branch_rate()["samples_to_converge"] is None
