"""The walker's goal certified on its post-impact section (lqrtree.goal.sections, issue 22): the share
of `lqrtree evaluate`'s region states in the goal's certified funnel (its own goal_funnel_fraction)
against the time-indexed goal's, the goal's controller alone from those states, and SPEC's success
of states drawn inside the funnel.

    .venv/bin/python benchmarks/section_goal.py [--tree DIR] [--samples 1000] [--inside 300]

Without ``--tree`` the goal is made (the time-indexed goal of seed 0, then E_0); with it, a tree
built with ``--goal-funnel sections`` supplies its goal.
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.evaluation import region_states, rollouts, success  # noqa: E402
from lqrtree.goal.certify import section_goal  # noqa: E402
from lqrtree.systems import get_system  # noqa: E402
from lqrtree.tree import Tree, load  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default=None)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--inside", type=int, default=300)
    ap.add_argument("--json", default="section_goal.json")
    a = ap.parse_args()
    t0 = time.perf_counter()
    if a.tree:
        built = load(a.tree)
        sys_, goal = built.system, built.goal
    else:
        sys_ = get_system("compass-gait")
        goal = section_goal(sys_, seed=0)
    t_goal = time.perf_counter() - t0
    tree = Tree(sys_, goal=goal)
    X = region_states(sys_, a.samples, 0)
    t0 = time.perf_counter()
    in_funnel = goal.holds(sys_, X, "basin") & sys_.admissible(X)
    in_rows = np.array([len(tree.containing(x)) > 0 for x in X]) & sys_.admissible(X)
    t_holds = time.perf_counter() - t0
    root = success(tree, rollouts(tree, X, root_only=True))
    # states drawn inside the certified funnel, their own stream, under the goal's controller alone
    rng = np.random.default_rng([0, 0x5EC])
    inside, drawn = [], 0
    while len(inside) < a.inside and drawn < 200 * a.inside:
        Y = sys_.sample_states(sys_.eval_region, rng, 2000)
        drawn += len(Y)
        inside.extend(Y[goal.holds(sys_, Y, "core")])
    inside = np.array(inside[:a.inside])
    ok_inside = success(tree, rollouts(tree, inside, root_only=True)) if len(inside) else np.zeros(0, bool)
    out = {"commit": git_rev(), "machine": machine(), "samples": a.samples, "goal_s": t_goal,
           "goal_funnel_fraction": float(in_funnel.mean()),
           "share_in_the_rows_basin_alone": float(in_rows.mean()),
           "root_only_success_fraction": float(root.mean()),
           "ratio_to_root_only": float(in_funnel.mean() / max(root.mean(), 1e-12)),
           "holds_s_per_state": t_holds / a.samples,
           "inside": {"states": int(len(inside)), "drawn": int(drawn), "success": float(ok_inside.mean())
                      if len(inside) else None},
           "certificate": goal.info.get("sections", {})}
    out["certificate"] = {k: out["certificate"].get(k) for k in ("states", "failed", "lam", "max_image_level",
                                                                 "epsilon_boundary", "epsilon_interior")}
    print(out)
    write_json(a.json, out)


if __name__ == "__main__":
    main()
