"""Would two ellipsoids per block certify more than one?  On random branches of a fitted walker
tree (``--funnels fitted``, the walker's default), per certified block: ``--per-block`` states at radii up to
``--radius`` region units about random rows, labelled by the fitted funnels' own verdicts
(lqrtree.funnels.fitted.passes, on the tree below the branch); one half fits, the other counts.
Printed: of the held-out states that walk, how many the certified ellipsoid holds, how many the
best single ellipsoid fitted to the other half holds (failures excluded at y / 1.4, as the fit
does) and how many failing states it holds with them, and the same for that ellipsoid and a
second one fitted to the walking states the first misses.

    .venv/bin/python benchmarks/experiments/ellipsoid_union.py --tree out/fitH600 [--branches 4] [--seed 1]
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/, for common
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.funnels.fitted import FittedOptions, _ball, _blocks, passes  # noqa: E402
from lqrtree.funnels.geometry import region_scale  # noqa: E402
from lqrtree.funnels.levelset import fit_level  # noqa: E402
from lqrtree.tree import load  # noqa: E402


def inside(Q, Y):
    return np.einsum("bi,ij,bj->b", Y, Q, Y) <= 1


def branch_chain(tree, nd):
    """Branch ``nd`` re-installed on the tree below it (its certified forms): (chain, first piece)."""
    fl = tree.flat()
    idx = [i for i, p in enumerate(tree.pieces) if p.node == nd]
    last = tree.pieces[idx[-1]]
    sub, t_row = tree.down_from(int(fl.offsets[last.next_piece] + last.next_index))
    first = len(sub.pieces)
    sols = [tree.pieces[i].sol for i in idx]
    sub.add_node(sols, [tree.pieces[i].rho for i in idx], t_row, impacts=[True] * (len(sols) - 1),
                 forms=[tree.pieces[i].form for i in idx])
    return sub, first


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", required=True)
    ap.add_argument("--branches", type=int, default=4)
    ap.add_argument("--per-block", type=int, default=400)
    ap.add_argument("--radius", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default="ellipsoid_union.json")
    a = ap.parse_args()
    tree = load(a.tree)
    sys_, D, rng = tree.system, region_scale(tree.system), np.random.default_rng(a.seed)
    margin = FittedOptions().margin
    nodes = sorted({p.node for p in tree.pieces if p.node > 0})
    pick = [int(v) for v in rng.choice(nodes, size=min(a.branches, len(nodes)), replace=False)]
    tot = dict.fromkeys(["walk", "certified", "single", "single_failing", "union", "union_failing", "fail"], 0)
    for nd in pick:
        sub, first = branch_chain(tree, nd)
        fl = sub.flat()
        for b in _blocks(fl, range(first, len(sub.pieces)), FittedOptions().blocks):
            if fl.rho[b[0]] <= 0:
                continue
            rows = b[rng.integers(len(b), size=a.per_block)]
            Y = _ball(rng, a.per_block, sys_.n, 0.05, a.radius)
            X = fl.x0[rows] + D * Y
            adm = sys_.admissible(X)
            ok = passes(sub, X, rows, branch_from=first)[adm]
            Y = Y[adm]
            fit = np.arange(len(Y)) % 2 == 0
            g, bad = Y[fit & ok], Y[fit & ~ok] / margin
            try:
                Q1 = fit_level(g, np.ones(len(g)), bad, a.radius, 2).Q
                rest = g[~inside(Q1, g)]
                Q2 = fit_level(rest, np.ones(len(rest)), bad, a.radius, 2).Q if len(rest) > 3 else None
            except RuntimeError:
                continue
            W, F = Y[~fit & ok], Y[~fit & ~ok]
            Qc = D[:, None] * fl.form[b[0]] * D[None, :]
            union_w = inside(Q1, W) | (inside(Q2, W) if Q2 is not None else False)
            union_f = inside(Q1, F) | (inside(Q2, F) if Q2 is not None else False)
            for k, v in [("walk", len(W)), ("fail", len(F)), ("certified", inside(Qc, W).sum()),
                         ("single", inside(Q1, W).sum()), ("single_failing", inside(Q1, F).sum()),
                         ("union", union_w.sum()), ("union_failing", union_f.sum())]:
                tot[k] += int(v)
        print(f"after branch {nd}: {tot}", flush=True)
    w = max(tot["walk"], 1)
    print(f"of {tot['walk']} held-out states that walk: certified {tot['certified'] / w:.2f}, one ellipsoid "
          f"{tot['single'] / w:.2f} (+{tot['single_failing']} failing), two {tot['union'] / w:.2f} "
          f"(+{tot['union_failing']} failing)")
    write_json(a.json, {"tree": a.tree, "branches": pick, "per_block": a.per_block, "radius": a.radius,
                        "counts": tot, "commit": git_rev(), "machine": machine()})


if __name__ == "__main__":
    main()
