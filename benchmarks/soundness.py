"""Issue 4, item 4: what each certificate costs and buys, on the same pendulum branches.

For each verifier (sampling, simulation per branch, sos): verification time, funnel volume (area of the
ellipse slices summed over the grid, relative to the sampling verifier's), and the fraction of
states drawn uniformly inside the funnel (at uniformly random grid times) that end in the end set
when simulated without noise along the branch.  Writes benchmarks/results/soundness.json and a
figure comparing the three funnels of one branch, benchmarks/results/soundness_funnels.png.

    .venv/bin/python benchmarks/soundness.py [--branches 8] [--states 400]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import RESULTS, git_rev, machine, write_json  # noqa: E402

import matplotlib  # noqa: E402
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from lqrtree.control import lqr, tvlqr  # noqa: E402
from lqrtree.planner import BuildOptions, certify_branch, goal_tree  # noqa: E402
from lqrtree.plots import slice_polygons  # noqa: E402
from lqrtree.systems import Pendulum  # noqa: E402
from lqrtree.trajopt import collocate  # noqa: E402
from lqrtree.funnels.falsification import end_set_hits  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--branches", type=int, default=8)
ap.add_argument("--states", type=int, default=400)
a = ap.parse_args()
sys_ = Pendulum()
verifiers = ("sampling", "simulation", "sos")
rng = np.random.default_rng(0)
goal = goal_tree(sys_, BuildOptions(verifier="sos"), rng).pieces[0]
K, S = lqr(sys_, sys_.x_goal, sys_.u_goal)
rho_goal = float(goal.rho[0])
stats = {v: {"time_s": [], "area": [], "ok": 0, "n": 0} for v in verifiers}
example = None
made = 0
while made < a.branches:
    xs = sys_.sample_region.sample(rng)
    res = collocate(sys_, sys_.x_goal + sys_.wrap(xs - sys_.x_goal), sys_.x_goal, rng=rng)
    if not res.success:
        continue
    sol = tvlqr(sys_, res.trajectory, S)[0]
    rhos = {}
    for v in verifiers:
        t0 = time.perf_counter()
        try:
            # per branch: the tree-level falsification (the simulation verifier's default in a
            # build) has no funnel of its own before the tree's rollouts shrink it
            rhos[v] = certify_branch(sys_, [sol], rho_goal, BuildOptions(verifier=v, tree_falsification=False),
                                     np.random.default_rng(made)).rhos[0]
        except Exception:
            rhos[v] = np.zeros(len(sol.t))
        stats[v]["time_s"].append(time.perf_counter() - t0)
    made += 1
    if example is None:
        example = (sol, rhos)
    for v, rho in rhos.items():
        area = float(np.sum(np.pi * np.maximum(rho, 0) / np.sqrt(np.linalg.det(sol.S))))
        stats[v]["area"].append(area)
        hits = end_set_hits(sys_, sol, rho, rho_goal, a.states, rng)
        stats[v]["ok"] += int(hits.sum())
        stats[v]["n"] += len(hits)

base = np.array(stats["sampling"]["area"])
rows = []
for v in verifiers:
    s = stats[v]
    rows.append({"verifier": v, "branches": a.branches, "verify_time_s_mean": float(np.mean(s["time_s"])),
                 "funnel_area_vs_sampling_median": float(np.median(np.array(s["area"]) / base)),
                 "states": s["n"], "in_funnel_end_set_fraction": s["ok"] / max(s["n"], 1)})
    r = rows[-1]
    print(f"{v:10s}: {r['verify_time_s_mean']:.2f} s per branch; funnel area / sampling's (median) "
          f"{r['funnel_area_vs_sampling_median']:.2f}; {r['states']} states inside, "
          f"{r['in_funnel_end_set_fraction']:.4f} end in the end set")
write_json("soundness.json", {"system": "pendulum", "rows": rows, "machine": machine(), "commit": git_rev()})

sol, rhos = example
fig, ax = plt.subplots(figsize=(7, 5.5))
for v, color in zip(verifiers, ("tab:blue", "tab:orange", "tab:green")):
    keep = np.nonzero(rhos[v] > 0)[0][::2]
    if len(keep):
        polys = slice_polygons(sol.S[keep], rhos[v][keep], sol.x0[keep], 0, 1)
        ax.add_collection(PolyCollection(list(polys), facecolors="none", edgecolors=color, alpha=0.5, lw=0.6))
    ax.plot([], [], color=color, label=v)
ax.plot(sol.x0[:, 0], sol.x0[:, 1], "k-", lw=1.5, label="nominal")
ax.autoscale_view()
ax.set_xlabel("theta")
ax.set_ylabel("thetadot")
ax.legend()
ax.set_title("one pendulum branch: funnel slices certified by each verifier")
fig.tight_layout()
path = os.path.join(RESULTS, "soundness_funnels.png")
fig.savefig(path, dpi=120)
print("wrote", path)
