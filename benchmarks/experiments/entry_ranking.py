"""Which entry candidates walk, from where (issue 33, item 2: a ranking learned offline).

For region states that no funnel of a walker tree holds, every candidate of entry by simulation
(``lqrtree.policy.entry.candidates``: the K nearest pieces by V/rho, each entered at three clocks) is
rolled out to its verdict (the gait's basin, a fall, or its time limit), not only until the first
one walks.  Written (benchmarks/results/entry_ranking.json): the figures below.

* ``first``: the V/rho rank of the first candidate that walks (what today's search settles on);
* how often the winner lies in the first k of the V/rho order;
* leave-one-out k-nearest-neighbour ranking: order a state's candidates by how many of its nearest
  training states (scaled by the region's widths) were walked by the same piece and shift, and
  count how often a walking candidate is among the first k of that order.

    .venv/bin/python benchmarks/experiments/entry_ranking.py --tree DIR [--states 200] [--seed 1]
"""
import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from common import write_json  # noqa: E402
from walker_call import region_groups  # noqa: E402

from lqrtree.closedloop.simulation import simulate  # noqa: E402
from lqrtree.closedloop.tracking import Tracker  # noqa: E402
from lqrtree.policy import BatchPolicy  # noqa: E402
from lqrtree.policy.entry import _in_goal, candidates  # noqa: E402
from lqrtree.tree import load  # noqa: E402


def verdicts(pol, X, t=0.0):
    """(B, C) bool: which candidate rows of each state walk into the goal; (B, C) the rows;
    (B, C) the time each took to walk (inf: never)."""
    opt = pol.chooser.options
    inner = Tracker(pol.chain)
    fl, sys_ = pol.fl, pol.sys
    C = candidates(pol, X, opt.candidates, opt.shifts_s)
    B, k = C.shape
    ok = np.zeros((B, k), dtype=bool)
    when = np.full((B, k), np.inf)
    r = C.reshape(-1)
    x = np.repeat(X, k, axis=0)
    inner.reset(len(x))
    inner.piece = fl.piece[r].copy()
    inner.offset = inner.entry_clock(x, r) - t
    limit = fl.tgo[r] + opt.slack_s
    live = np.arange(len(x))
    now = t
    while len(live):
        roll = simulate(sys_, inner, x, opt.check_s, sys_.control_dt, t0=now)
        now += opt.check_s
        x = roll.x[:, -1]
        done = _in_goal(inner, now, x) & ~roll.fallen
        ok.reshape(-1)[live[done]] = True
        when.reshape(-1)[live[done]] = now - t
        keep = ~done & ~roll.fallen & (now - t < limit[live])
        live, x = live[keep], x[keep]
        inner.select(keep)
    return ok, C, when


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tree", required=True)
    ap.add_argument("--states", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="entry_ranking.json")
    a = ap.parse_args()
    tree = load(a.tree)
    sys_ = tree.system
    X = region_groups(tree, a.states, a.seed)["no_funnel"]
    pol = BatchPolicy(tree)
    t0 = time.perf_counter()
    parts = [verdicts(pol, X[i:i + 20]) for i in range(0, len(X), 20)]
    ok = np.concatenate([p[0] for p in parts])
    C = np.concatenate([p[1] for p in parts])
    when = np.concatenate([p[2] for p in parts])
    wall = time.perf_counter() - t0
    fl = pol.fl
    piece = fl.piece[C]
    shift = np.tile(np.arange(1 + len(pol.chooser.options.shifts_s)), C.shape[1] // (1 + len(pol.chooser.options.shifts_s)))
    found = ok.any(1)
    first = np.where(found, ok.argmax(1), -1)
    ks = [1, 3, 6, 12, 24, 48, 96, 192, 384, C.shape[1]]
    in_first = {k: float((found & (first < k)).sum() / max(found.sum(), 1)) for k in ks}
    # leave-one-out kNN: a state's candidates scored by its neighbours' walking (piece, shift)
    scale = np.asarray(sys_.eval_region.high) - np.asarray(sys_.eval_region.low)
    Z = X / scale
    D = np.linalg.norm(Z[:, None] - Z[None], axis=-1)
    np.fill_diagonal(D, np.inf)
    walked = [set(zip(piece[j][ok[j]].tolist(), shift[ok[j]].tolist())) for j in range(len(X))]
    knn = {}
    for nn in (5, 10, 20):
        hit = {k: 0 for k in ks}
        for i in np.nonzero(found)[0]:
            near = np.argsort(D[i])[:nn]
            votes = np.zeros(C.shape[1])
            for j in near:
                w = 1.0 / (1e-9 + D[i, j])
                for c in range(C.shape[1]):
                    if (piece[i, c], shift[c]) in walked[j]:
                        votes[c] += w
            order = np.lexsort((np.arange(C.shape[1]), -votes))
            rank = np.nonzero(ok[i][order])[0][0]
            for k in ks:
                hit[k] += rank < k
        knn[nn] = {k: hit[k] / max(found.sum(), 1) for k in ks}
    out = {"tree": a.tree, "states": int(len(X)), "seed": a.seed, "candidates": int(C.shape[1]),
           "found_fraction": float(found.mean()), "wall_time_s": wall,
           "walking_candidates_median": float(np.median(ok[found].sum(1))) if found.any() else 0,
           "time_to_goal_s_median": float(np.median(when[found].min(1))) if found.any() else None,
           "first_in_first_k_of_vrho": in_first, "knn_walker_in_first_k": knn,
           "pieces_that_walk_some_state": int(len(set(piece[ok].tolist())))}
    write_json(a.out, out)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
