"""A tree against the walker's measured ceiling, on the ceiling's own states (issue 11).

`benchmarks/ceiling.py` stores each state it tried (`per_state[i].x0`, the first N states of
`lqrtree evaluate --seed S`) and whether a trajectory into the gait was found and walked; this
runs a tree's policy from the same states, with entry by simulation and with the nearest funnel,
and prints the tree's success as a share of the ceiling.

    .venv/bin/python benchmarks/experiments/ceiling_compare.py DIR [--ceiling benchmarks/results/ceiling.json]
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/, for common
from common import RESULTS  # noqa: E402

from lqrtree.evaluation import success, rollouts  # noqa: E402
from lqrtree.tree import load  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--ceiling", default=os.path.join(RESULTS, "ceiling.json"))
    a = ap.parse_args()
    with open(a.ceiling) as fh:
        d = json.load(fh)
    X = np.array([p["x0"] for p in d["per_state"]])
    ceil = np.array([p["success"] for p in d["per_state"]], dtype=bool)
    tree = load(a.dir)
    ok = success(tree, rollouts(tree, X))
    near = success(tree, rollouts(tree, X, entry=False))
    print(f"{len(X)} states of {a.ceiling} (ceiling {ceil.mean():.3f}, the gait's controller "
          f"{d['root_only_success_fraction']:.3f})")
    print(f"tree, entry by simulation: {ok.mean():.3f} = {ok.mean() / ceil.mean():.2f} x the ceiling "
          f"(both {int((ok & ceil).sum())}, the tree only {int((ok & ~ceil).sum())}, "
          f"the ceiling only {int((~ok & ceil).sum())})")
    print(f"tree, nearest funnel: {near.mean():.3f} = {near.mean() / ceil.mean():.2f} x the ceiling")


if __name__ == "__main__":
    main()
