"""Time per call of a walker tree's controller (issue 23): the first call, from region states in
and out of the tree's funnels, and every later call of a closed loop, with entry by simulation
(the walker's default) and with entry by the nearest funnel.

Each state gets a fresh ``tree.controller()``; its first call is timed (the look-up, and for a
state in no funnel the entry rule), then the loop runs ``--seconds`` of the hybrid model at the
system's control rate with every call timed (hand-overs, strikes and re-look-ups included).

    .venv/bin/python benchmarks/walker_call.py --tree out/compass-gait [--states 40] [--seconds 2]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.closedloop.simulation import step_hybrid  # noqa: E402
from lqrtree.evaluation import region_states  # noqa: E402
from lqrtree.tree import load  # noqa: E402


def stats(a) -> dict:
    a = np.asarray(a) * 1e3
    if not len(a):
        return {"calls": 0}
    return {"calls": int(len(a)), "median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def region_groups(tree, states: int, seed: int) -> dict:
    """The first ``states`` states of a 4000-state region draw in the tree's funnels, and in none."""
    X = region_states(tree.system, 4000, seed)
    held = np.array([tree.contains(x) for x in X])
    return {"in_funnel": X[held][:states], "no_funnel": X[~held][:states]}


def measure(tree, X: np.ndarray, entry: bool, seconds: float) -> dict:
    sys_ = tree.system
    dt = sys_.control_dt
    first, later = [], []
    for x0 in X:
        ctrl = tree.controller(entry=entry)
        x = np.asarray(x0, float).copy()
        t0 = time.perf_counter()
        u = ctrl(0.0, x)
        first.append(time.perf_counter() - t0)
        t = 0.0
        for _ in range(int(round(seconds / dt))):
            xn, _, _ = step_hybrid(sys_, x[None], np.atleast_1d(u)[None], dt)
            x, t = xn[0], t + dt
            if not sys_.admissible(x[None])[0]:
                break
            t0 = time.perf_counter()
            u = ctrl(t, x)
            later.append(time.perf_counter() - t0)
    return {"first": stats(first), "later": stats(later)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default="out/compass-gait")
    ap.add_argument("--states", type=int, default=40, help="states of each kind (in / out of funnels)")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    tree = load(a.tree)
    groups = region_groups(tree, a.states, a.seed)
    tree.controller(entry=True)(0.0, groups["no_funnel"][0])     # compile the kernels before timing
    out = {"tree": a.tree, "nodes": tree.n_nodes, "seconds": a.seconds, "commit": git_rev(), "machine": machine()}
    for rule, entry in (("simulation", True), ("nearest", False)):
        for kind, Xg in groups.items():
            r = measure(tree, Xg, entry, a.seconds)
            out[f"{rule}/{kind}"] = r
            f, lt = r["first"], r["later"]
            print(f"entry {rule:10s} {kind:9s} ({f['calls']} states): first call median {f.get('median_ms', 0):.2f} ms, "
                  f"max {f.get('max_ms', 0):.1f} ms; later calls ({lt['calls']}) median {lt.get('median_ms', 0) * 1e3:.0f} µs, "
                  f"p99 {lt.get('p99_ms', 0):.2f} ms, max {lt.get('max_ms', 0):.1f} ms", flush=True)
    print("wrote", write_json("walker_call.json", out))


if __name__ == "__main__":
    main()
