"""Per-state success of a tree on ``lqrtree evaluate``'s region draw, saved, so that two codes (or
two trees) can be compared state by state; with --compare, the states that this run counts and
an earlier file does not, and, for a walker, how many of this run's successful rollouts from them
put the swing foot below the ground in front (the fall of 90751d2: legs passing with the stance
leg past vertical, where Drake's witness strikes): run today's code first, then an older one.

    .venv/bin/python benchmarks/experiments/per_state_success.py out/s600 --samples 300 --seed 0 --save a.npy
    PYTHONPATH=<a worktree of an older commit> .venv/bin/python benchmarks/experiments/per_state_success.py \
        out/s600 --samples 300 --seed 0 --save b.npy --compare a.npy

(docs/walker.md, "The demo's funnels, and the foot rule's share of the old successes".)
"""
import argparse

import numpy as np

from lqrtree.evaluation import region_states, rollouts, success
from lqrtree.tree import load


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tree")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", help="write the per-state successes (.npy)")
    ap.add_argument("--compare", help="an earlier run's .npy on the same states")
    a = ap.parse_args()
    tree = load(a.tree)
    X = region_states(tree.system, a.samples, a.seed)
    roll = [rollouts(tree, X[i:i + 100], seed=a.seed + i) for i in range(0, len(X), 100)]
    ok = np.concatenate([success(tree, r) for r in roll])
    print(f"{a.tree}: success {ok.mean():.3f} ({ok.sum()} of {len(ok)})")
    if a.save:
        np.save(a.save, ok)
    if a.compare:
        other = np.load(a.compare)
        lost, won = np.nonzero(other & ~ok)[0], np.nonzero(ok & ~other)[0]
        print(f"counted by {a.compare} only: {lost.tolist()}; by this run only: {won.tolist()}")
        if tree.system.hybrid:
            xs = np.concatenate([r.x for r in roll])
            hit = (~tree.system.admissible(xs[won])).any(axis=1)      # the swing foot below the ground in front
            print(f"of the {len(won)} this run counts alone, {int(hit.sum())} put the swing foot "
                  "below the ground in front on the way")


if __name__ == "__main__":
    main()
