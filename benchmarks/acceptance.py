"""Acceptance runs of issues 2 and 3: `lqrtree build SYSTEM` (defaults) and `evaluate`.

    .venv/bin/python benchmarks/acceptance.py --system pendulum|cart-pole|compass-gait
        [--verifier V] [--seed N] [--samples N] [--inside N] [--workers N] [--time-limit S] [--tag T]

Writes benchmarks/results/<system>_<verifier>_seed<N>.json (build report, evaluation, machine,
commit).  --time-limit stops a build that has not converged by then (reported as such).
--inside N also runs the policy from N states drawn inside the tree's funnels (`evaluate --inside`,
seed 0), the soundness figure that a region draw cannot give a thin tree.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import build_and_evaluate, git_rev, machine, write_json  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--system", default="pendulum")
    ap.add_argument("--verifier", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=500)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--time-limit", type=float, default=None)
    ap.add_argument("--inside", type=int, default=0, metavar="N")
    ap.add_argument("--tag", default="", help="suffix of the result file and tree folder (e.g. workers2)")
    a = ap.parse_args()
    suffix = f"_{a.tag}" if a.tag else ""
    commit = git_rev()               # the code that runs, not what the tree holds when it ends
    res = build_and_evaluate(a.system, a.verifier, a.seed, a.max_iter, a.samples,
                             os.path.join("out", "bench", f"{a.system}_{a.verifier or 'default'}{suffix}"), workers=a.workers,
                             time_limit_s=a.time_limit)
    b, e = res["build"], res["evaluate"]
    tb = b["time_breakdown_s"]
    print(f"{a.system} build: verifier {b['verifier']}, seed {b['seed']}, converged {b['converged']}, "
          f"{b['samples']} samples, {b['nodes']} nodes, {b['wall_time_s']:.1f} s wall "
          f"(trajopt {tb['trajopt']:.1f} s, tvlqr {tb['tvlqr']:.1f} s, verify {tb['verify']:.1f} s); "
          f"failures {b['failure_reasons']}")
    print(f"{a.system} evaluate ({e['samples']} samples, seed {e['seed']}): success {e['success_fraction']:.4f}, "
          f"in funnel {e['in_funnel_fraction']:.4f}, in-funnel success {e['in_funnel_success_fraction']:.4f}, "
          f"root only {e['root_only_success_fraction']:.4f}, {e['wall_time_s']:.1f} s")
    if a.inside:
        from lqrtree.evaluation import evaluate
        from lqrtree.tree import load
        ins = evaluate(load(os.path.join("out", "bench", f"{a.system}_{a.verifier or 'default'}{suffix}")), a.inside, 0,
                       inside=True)
        res["evaluate_inside"] = ins
        print(f"{a.system} states drawn in funnels ({ins['samples']}): success {ins['success_fraction']:.4f}, "
              f"goal alone {ins['root_only_success_fraction']:.4f}, {ins['wall_time_s']:.1f} s")
    res.update(machine=machine(), commit=commit, time_limit_s=a.time_limit, workers=a.workers,
               max_iter=a.max_iter)
    print("wrote", write_json(f"{a.system}_{b['verifier']}_seed{a.seed}{suffix}.json", res))


# worker processes (--workers > 1, forkserver) import this file: the run must not start again there
if __name__ == "__main__":
    main()
