"""The first control call of a walker tree's controller from region states that no funnel holds
(issue 33: entry by simulation's verdicts), before and after a change of the code: its time
(median, p90, max), how many states entry by simulation found a candidate for, and how many walk
(the evaluation's success test, under the batch policy: the same choices).

The states are ``benchmarks/walker_call.py``'s (the first ``--states`` of a 4000-state region draw
that the tree does not claim), each with a fresh ``tree.controller()`` and timed as there.  With
``--before DIR`` the same measurement runs first in a subprocess on the package at DIR (e.g.
``git worktree add /tmp/base 36c71ea``), then on this checkout's.

    .venv/bin/python benchmarks/entry_calls.py --tree DIR [--states 30] [--before /tmp/base] [--out NAME]
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import git_rev, machine, write_json  # noqa: E402
from walker_call import region_groups, stats  # noqa: E402

import lqrtree  # noqa: E402
from lqrtree.evaluation import rollouts, success  # noqa: E402
from lqrtree.policy import BatchPolicy  # noqa: E402
from lqrtree.tree import load  # noqa: E402


def run(tree_dir: str, states: int, seed: int) -> dict:
    tree = load(tree_dir)
    X = region_groups(tree, states, seed)["no_funnel"]
    tree.controller(entry=True)(0.0, X[0])           # compile the kernels before timing
    first = []
    for x in X:                                      # as walker_call.measure times a first call
        ctrl = tree.controller(entry=True)
        t0 = time.perf_counter()
        ctrl(0.0, x)
        first.append(time.perf_counter() - t0)
    pol = BatchPolicy(tree)
    pol.reset(len(X))
    found = pol.chooser.choose(pol, X, 0.0)[1]
    walks = success(tree, rollouts(tree, X))
    first = np.array(first)
    return {"package": os.path.dirname(lqrtree.__file__), "first": stats(first), "first_found": stats(first[found]),
            "first_not_found": stats(first[~found]), "found": int(found.sum()), "walks": int(walks.sum()),
            "walks_found": int(walks[found].sum()), "states": int(len(X))}


def line(name: str, r: dict) -> str:
    f, a, b = r["first"], r["first_found"], r["first_not_found"]
    return (f"{name:7s} first call median {f['median_ms']:6.1f} ms, p90 {f['p90_ms']:6.1f} ms, max "
            f"{f['max_ms']:6.1f} ms (found: median {a.get('median_ms', 0):6.1f}, not: {b.get('median_ms', 0):6.1f}); "
            f"found {r['found']}/{r['states']}, walk {r['walks']}/{r['states']} ({r['walks_found']} of the found)"
            f"   [{r['package']}]")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default="out/compass-gait")
    ap.add_argument("--states", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--before", default=None, help="the package's root to measure first (PYTHONPATH)")
    ap.add_argument("--out", default="entry_calls.json", help="the result file's name in benchmarks/results/")
    ap.add_argument("--raw", action="store_true", help=argparse.SUPPRESS)     # the subprocess's JSON
    a = ap.parse_args()
    if a.raw:
        print(json.dumps(run(a.tree, a.states, a.seed)))
        return
    out = {"tree": a.tree, "states": a.states, "seed": a.seed, "commit": git_rev(), "machine": machine()}
    if a.before:
        env = dict(os.environ, PYTHONPATH=os.path.abspath(a.before))
        cmd = [sys.executable, os.path.abspath(__file__), "--raw", "--tree", a.tree, "--states", str(a.states),
               "--seed", str(a.seed)]
        out["before"] = json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True,
                                                  text=True).stdout.strip().splitlines()[-1])
        print(line("before", out["before"]), flush=True)
    out["after"] = run(a.tree, a.states, a.seed)
    print(line("after", out["after"]))
    if a.before:
        ratio = out["before"]["first"]["median_ms"] / out["after"]["first"]["median_ms"]
        print(f"median first call {ratio:.1f}x shorter")
    print("wrote", write_json(a.out, out))


if __name__ == "__main__":
    main()
