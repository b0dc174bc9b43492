"""Issue 3, item 4: the paper's jump Riccati S- = A_cd' S+ A_cd against the saltation matrix.

For each linearisation of the impact: the periodic Riccati (Alg. 1) iterations, the closed-loop
walk of the cycle's TVLQR without noise (steps before a fall, of 100) and with sigma = 0.05 noise
(falls out of 40 rollouts of 20 steps), and what one heel strike does to V: states at V = level a
few grid steps before the impact, run through it at 1.4 kHz, V afterwards / level (median, max).

    .venv/bin/python benchmarks/experiments/jump_comparison.py
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/, for common
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.funnels.geometry import ellipsoid_samples  # noqa: E402
from lqrtree.goal.gait import GaitOptions, find_limit_cycle
from lqrtree.goal import CycleGoal
from lqrtree.tree import Tree
from lqrtree.goal.riccati import periodic_tvlqr  # noqa: E402
from lqrtree.policy import BatchPolicy  # noqa: E402
from lqrtree.closedloop.simulation import simulate  # noqa: E402
from lqrtree.systems import get_system  # noqa: E402

walker = get_system("compass-gait")
cycle = find_limit_cycle(walker)
rows = []
for jump in ("saltation", "reset"):
    sol, info = periodic_tvlqr(walker, cycle, GaitOptions(jump=jump))
    tree = Tree(walker, goal=CycleGoal(sol, np.full(len(sol.t), 1e9), None))

    def walk(n, steps, sigma, seed):
        pol = BatchPolicy(tree, relookup=False)
        pol.reset(n)
        pol.start_at(np.zeros(n, dtype=int))
        return simulate(walker, pol, np.tile(sol.x0[0], (n, 1)), steps * cycle.period + 0.2, 0.005,
                        sigma=sigma, rng=np.random.default_rng(seed))

    clean = walk(1, 100, 0.0, 0)
    noisy = walk(40, 20, 0.05, 1)
    G, h = len(sol.t), sol.t[1] - sol.t[0]
    level, w, dt = 1e-4, 12, (sol.t[1] - sol.t[0]) / 10
    X = sol.x0[G - 1 - w] + ellipsoid_samples(sol.S[G - 1 - w], level, 200, np.random.default_rng(2))
    pol = BatchPolicy(tree, relookup=False)
    pol.reset(len(X))
    pol.start_at(np.full(len(X), G - 1 - w))
    roll = simulate(walker, pol, X, round((2 * w) * h / dt) * dt, dt)
    xe = roll.x[:, -1]
    pol(roll.t[-1], xe)
    i0, i1, a, x0 = pol.nominal(roll.t[-1] + pol.offset)
    d = xe - x0
    ratio = np.einsum("bi,bij,bj->b", d, tree.flat().form[i0], d) / level
    eig = np.linalg.eigvalsh(sol.S)
    row = {"jump": jump, "riccati_iterations": info["iterations"], "riccati_converged": info["converged"],
           "steps_without_noise": int(clean.impacts[0]), "fell_without_noise": bool(clean.fallen[0]),
           "falls_with_noise_of_40": int(noisy.fallen.sum()),
           "impact_V_ratio_median": float(np.median(ratio)), "impact_V_ratio_max": float(ratio.max()),
           "S_eig_min": float(eig.min()), "S_eig_max": float(eig.max())}
    rows.append(row)
    print(f"{jump:9s}: Alg. 1 {info['iterations']} iterations; no noise {row['steps_without_noise']} steps"
          f"{' then fell' if row['fell_without_noise'] else ''}; sigma 0.05: {row['falls_with_noise_of_40']}/40 fell; "
          f"V after/before one impact: median {row['impact_V_ratio_median']:.2f}, max {row['impact_V_ratio_max']:.2f}; "
          f"S eigenvalues {row['S_eig_min']:.1e} .. {row['S_eig_max']:.1e}")
print("wrote", write_json("jump_comparison.json", {"cycle": cycle.summary(), "rows": rows,
                                                    "machine": machine(), "commit": git_rev()}))
