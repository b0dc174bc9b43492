"""Issue 2 acceptance, cart-pole: `lqrtree build cart-pole` (defaults, seed 0) and `evaluate --samples 1000`.

    .venv/bin/python benchmarks/cart_pole.py [--verifier V] [--seed N] [--workers N]

Writes benchmarks/results/cart_pole_seed0.json (build report, evaluation, machine, commit).
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import build_and_evaluate, git_rev, machine, write_json  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--verifier", default=None)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--max-iter", type=int, default=500)
ap.add_argument("--samples", type=int, default=1000)
ap.add_argument("--workers", type=int, default=1)
a = ap.parse_args()
res = build_and_evaluate("cart-pole", a.verifier, a.seed, a.max_iter, a.samples,
                         os.path.join("out", "bench", "cart-pole"), workers=a.workers)
b, e = res["build"], res["evaluate"]
tb = b["time_breakdown_s"]
print(f"cart-pole build: verifier {b['verifier']}, seed {b['seed']}, converged {b['converged']}, "
      f"{b['samples']} samples, {b['nodes']} nodes, {b['wall_time_s']:.1f} s wall "
      f"(trajopt {tb['trajopt']:.1f} s, tvlqr {tb['tvlqr']:.1f} s, verify {tb['verify']:.1f} s); "
      f"failures {b['failure_reasons']}")
print(f"cart-pole evaluate ({e['samples']} samples, seed {e['seed']}): success {e['success_fraction']:.4f}, "
      f"in funnel {e['in_funnel_fraction']:.4f}, in-funnel success {e['in_funnel_success_fraction']:.4f}, "
      f"root only {e['root_only_success_fraction']:.4f}, {e['wall_time_s']:.1f} s")
res.update(machine=machine(), commit=git_rev())
suffix = "" if a.verifier in (None, "sampling") else f"_{a.verifier}"
print("wrote", write_json(f"cart_pole{suffix}_seed{a.seed}.json", res))
