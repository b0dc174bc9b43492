"""A walker's branch funnels fitted to their rollouts (lqrtree.funnels.fitted, issue 22 item 2)
against the TVLQR's S, branch by branch: the branches of a built tree are certified again with
each variant of the fit's options, and the script prints, per variant, the mean over a branch's
rows of its slice's volume in region units (the product of the half-axes; rows without a funnel
count 0), the blocks certified and the time; then the same for the tree's own S-shaped levels.

    .venv/bin/python benchmarks/experiments/fitted_funnels.py --tree out/cg300 [--branches 5] [--seed 3]

The tree is any walker tree (its branches are re-certified on the tree below them); the figures
go to benchmarks/results/fitted_funnels.json.
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/, for common
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.funnels.certificate import Branch  # noqa: E402
from lqrtree.funnels.fitted import FittedOptions, fitted_funnel  # noqa: E402
from lqrtree.funnels.geometry import region_scale  # noqa: E402
from lqrtree.tree import load  # noqa: E402

VARIANTS = {
    "the first fit: 48 training states, a failure excluded at itself, passing tests not kept":
        FittedOptions(train=48, margin=1.0, keep_passing=False),
    "48 training states": FittedOptions(train=48),
    "failures excluded at themselves (margin 1)": FittedOptions(margin=1.0),
    "passing tests not kept": FittedOptions(keep_passing=False),
    "margin 1.6": FittedOptions(margin=1.6),
    "radius 1.0": FittedOptions(radius=1.0),
    "the default (144 training states, margin 1.4, passing tests kept, radius 1.5)": FittedOptions(),
}


def slice_volume(D, F, rho):
    """Product of the half-axes of {xbar' F xbar <= rho} in region units (0 where rho is 0)."""
    Fr = D[:, None] * F * D[None, :]
    return 0.0 if rho <= 0 else float(np.prod(np.sqrt(rho / np.linalg.eigvalsh(Fr))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", required=True)
    ap.add_argument("--branches", type=int, default=5)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", default="fitted_funnels.json")
    a = ap.parse_args()
    tree = load(a.tree)
    fl, D = tree.flat(), region_scale(tree.system)
    nodes = sorted({p.node for p in tree.pieces if p.node > 0})
    pick = [int(v) for v in np.random.default_rng(a.seed).choice(nodes, size=min(a.branches, len(nodes)), replace=False)]
    branches = []
    for nd in pick:
        idx = [i for i, p in enumerate(tree.pieces) if p.node == nd]
        last = tree.pieces[idx[-1]]
        branches.append((nd, idx, int(fl.offsets[last.next_piece] + last.next_index)))
    own = [np.mean([slice_volume(D, tree.pieces[i].funnel_form[k], tree.pieces[i].rho[k])
                    for i in idx for k in range(len(tree.pieces[i].rho))]) for _, idx, _ in branches]
    print(f"tree {a.tree}: branches {pick}")
    print(f"  its own funnels: mean slice volume x1e4 {np.round(np.array(own) * 1e4, 2).tolist()}")
    out = {"tree": a.tree, "branches": pick, "own_volume": own, "variants": {}}
    for name, opt in VARIANTS.items():
        vols, cert, t0 = [], [], time.perf_counter()
        for nd, idx, target in branches:
            c = fitted_funnel(Branch(tree.system, [tree.pieces[i].sol for i in idx], 1.0,
                                     np.random.default_rng(a.seed), tree=tree, target=target, fitted=opt))
            cert.append(f"{c.stats.certified}/{c.stats.blocks}")
            vols.append(0.0 if not c.rhos[0][0] > 0 else float(np.mean(
                [slice_volume(D, F[k], r[k]) for F, r in zip(c.forms, c.rhos) for k in range(len(r))])))
        dt = time.perf_counter() - t0
        ratio = float(np.mean(vols) / np.mean(own))
        print(f"  {name}: x1e4 {np.round(np.array(vols) * 1e4, 2).tolist()}, mean {np.mean(vols) * 1e4:.1f} "
              f"({ratio:.2f}x the tree's own), blocks certified {cert}, {dt:.1f} s")
        out["variants"][name] = {"volume": vols, "certified": cert, "seconds": dt, "ratio_to_own": ratio}
    write_json(a.json, {**out, "commit": git_rev(), "machine": machine()})


if __name__ == "__main__":
    main()
