"""Entry rules for a walker's states in no funnel, against entry by simulation (issue 23): success on
`lqrtree evaluate`'s region states, and how long the first call takes.

Rules: entry by simulation (the walker's default: the first of the nearest 768 candidate chains
whose model rollout walks into the goal); the nearest row by V/rho; the nearest branch start or
row in region units (D-scaled Euclidean, scipy's cKDTree); and an entry table decided ahead of
time: entry by simulation's own choices for M other region states (their own stream), looked up
by nearest neighbour in region units among the states it recovered.

    .venv/bin/python benchmarks/experiments/entry_rules.py DIR [--samples 120] [--table 800]
"""
import argparse
import os
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/, for common
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.closedloop.simulation import simulate  # noqa: E402
from lqrtree.closedloop.tracking import Tracker  # noqa: E402
from lqrtree.evaluation import region_states  # noqa: E402
from lqrtree.policy import BatchPolicy  # noqa: E402
from lqrtree.tree import load  # noqa: E402


class Nearest:
    """A chooser (lqrtree.closedloop.tracking.Tracker's ``chooser``): the flat row of ``rows``
    nearest in region units (states ``X_rows``, default the rows' own nominal states)."""

    def __init__(self, D, rows, X_rows):
        self.D, self.rows = D, rows
        self.kd = cKDTree(X_rows / D)

    def choose(self, policy, X, t):
        _, i = self.kd.query(X / self.D)
        return self.rows[i], np.ones(len(X), bool)


def success(tree, pol, X):
    sys_ = tree.system
    pol.reset(len(X))
    return tree.goal.success(sys_, simulate(sys_, pol, X, tree.horizon(), sys_.control_dt))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--samples", type=int, default=120)
    ap.add_argument("--table", type=int, default=800)
    ap.add_argument("--json", default="entry_rules.json")
    a = ap.parse_args()
    tree = load(a.dir)
    sys_, fl = tree.system, tree.flat()
    D = np.asarray(sys_.REGION_MARGIN, float)
    X = region_states(sys_, a.samples, 0)
    held = np.array([tree.contains(x) for x in X])
    out = {"commit": git_rev(), "machine": machine(), "tree": a.dir, "nodes": tree.n_nodes,
           "samples": a.samples, "in_funnel": float(held.mean()), "rules": {}}

    def record(name, ok, seconds):
        out["rules"][name] = {"success": float(ok.mean()), "success_outside_funnels": float(ok[~held].mean()),
                              "wall_s": seconds}
        print(name, out["rules"][name], flush=True)

    t0 = time.perf_counter()
    record("simulation", success(tree, BatchPolicy(tree), X), time.perf_counter() - t0)
    t0 = time.perf_counter()
    record("nearest V/rho", success(tree, BatchPolicy(tree, entry=False), X), time.perf_counter() - t0)
    starts = np.array([fl.offsets[i] for i, p in enumerate(tree.pieces)
                       if p.node > 0 and (i == 0 or tree.pieces[i - 1].node != p.node)])
    rows = np.nonzero(fl.rho > 0)[0]
    for name, r in (("nearest branch start (region units)", starts), ("nearest row (region units)", rows)):
        t0 = time.perf_counter()
        record(name, success(tree, Tracker(tree, relookup=True, chooser=Nearest(D, r, fl.x0[r])), X),
               time.perf_counter() - t0)
    # the table: entry by simulation's choices for other region states
    T = sys_.sample_states(sys_.eval_region, np.random.default_rng([7, 77]), a.table)
    T = T[[not tree.contains(x) for x in T]]
    pol = BatchPolicy(tree)
    t0 = time.perf_counter()
    chosen, found = [], []
    for k in range(0, len(T), 50):
        pol.reset(len(T[k:k + 50]))
        r, f = pol.chooser.choose(pol, T[k:k + 50], 0.0)
        chosen.append(r)
        found.append(f)
    chosen, found = np.concatenate(chosen), np.concatenate(found)
    out["table"] = {"states": int(len(T)), "found": int(found.sum()), "wall_s": time.perf_counter() - t0,
                    "median_neighbour_distance_region_units": float(np.median(
                        cKDTree(T / D).query(T / D, k=2)[0][:, 1]))}
    for m in sorted({len(T) // 8, len(T) // 4, len(T) // 2, len(T)}):
        keep = found[:m]
        t0 = time.perf_counter()
        ch = Nearest(D, chosen[:m][keep], T[:m][keep])
        record(f"table of {m} states ({int(keep.sum())} recovered)", success(tree, Tracker(tree, relookup=True,
                                                                                         chooser=ch), X),
               time.perf_counter() - t0)
    write_json(a.json, out)


if __name__ == "__main__":
    main()
