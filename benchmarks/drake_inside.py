"""States drawn inside a walker tree's funnels (as ``lqrtree evaluate --inside`` draws them), each
run in pydrake's own CompassGait and Simulator under the tree's controller (tests/drake_walker.py:
no fall, about ten steps in ten periods): the share that walks.

    .venv/bin/python benchmarks/drake_inside.py --tree out/fitH1800 [--samples 300] [--seed 0]
"""
import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from common import git_rev, machine, write_json  # noqa: E402
from drake_walker import walks_in_drake  # noqa: E402

from lqrtree.evaluation import funnel_states  # noqa: E402
from lqrtree.tree import load  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", required=True)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="drake_inside.json")
    a = ap.parse_args()
    tree = load(a.tree)
    X = funnel_states(tree, np.random.default_rng(a.seed), a.samples)
    t0 = time.perf_counter()
    ok = np.array([walks_in_drake(tree.system, tree, x) for x in X])
    dt = time.perf_counter() - t0
    print(f"{a.tree}: {ok.sum()} of {len(ok)} states drawn inside its funnels walk in Drake's simulator ({dt:.0f} s)")
    write_json(a.json, {"tree": a.tree, "samples": len(ok), "seed": a.seed, "walk": int(ok.sum()),
                        "failed_states": X[~ok].tolist(), "seconds": dt, "commit": git_rev(), "machine": machine()})


if __name__ == "__main__":
    main()
