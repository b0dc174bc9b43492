"""The paper's Table I on our own runs: every (system, verifier) cell built under a fixed seed,
evaluated on 1000 states, next to the paper's numbers (SPEC §7).

    .venv/bin/python benchmarks/table1.py [--quick] [--systems pendulum,cart-pole,compass-gait]
                                          [--verifiers sos,simulation,sampling] [--workers N]

Writes benchmarks/results/table1.json (rows: system, verifier, samples, nodes, wall_time_s,
trajopt_share, verify_share, success_fraction, in_funnel_success_fraction, ...) and table1.md.
--quick uses MAXITER 40 and 200 evaluation states: a check that runs in minutes, not the table.
A cell that cannot run yet is written with its reason instead of numbers.
--import FILE... takes cells from benchmarks/acceptance.py results (the same build and
evaluation); with --merge, cells run or imported now replace their old rows.
--soundness runs nothing new: for every row whose tree is still on disk (out/table1/, out/bench/;
recognised by its build report's samples and nodes) it draws 1000 states inside the tree's funnels that the tree claims
(`lqrtree evaluate --inside`, seed 0) and adds their success rate: a region draw leaves a walker's
tree with a handful of in-funnel states, too few to say anything.  With --systems / --verifiers
only those cells are drawn for; the others keep what they have.
"""
import argparse
import fcntl
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import RESULTS, git_rev, machine, write_json  # noqa: E402

PAPER = {  # SPEC §7: samples, nodes, planning time
    ("pendulum", "sos"): ("146", "146", "2 min"),
    ("pendulum", "simulation"): ("6068", "477", "0.5 h"),
    ("cart-pole", "simulation"): ("5821", "881", "2 h"),
    ("compass-gait", "sos"): ("252", "192", "6 h 21 min (23 % collocation, 58 % verification)"),
}

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--systems", default="pendulum,cart-pole,compass-gait")
    ap.add_argument("--verifiers", default="sos,simulation,sampling")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=None,
                    help="stop each build after this many seconds (the row then says converged: false)")
    ap.add_argument("--workers", type=int, default=1,
                    help="build workers per cell (make demo's walker: 2); the row records it")
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows of the existing table for the cells not run now")
    ap.add_argument("--import", dest="imports", nargs="*", default=[], metavar="JSON",
                    help="take cells from benchmarks/acceptance.py result files instead of running them "
                         "(the same build and evaluation: seed, MAXITER, 1000 states of seed 0)")
    ap.add_argument("--soundness", action="store_true",
                    help="add the success of 1000 states drawn inside each kept tree's funnels (runs no build)")
    ap.add_argument("--render", action="store_true",
                    help="run nothing: rewrite table1.md from table1.json (with --merge)")
    a = ap.parse_args()
    max_iter, samples = (40, 200) if a.quick else (500, 1000)

    from lqrtree.evaluation import evaluate  # noqa: E402
    from lqrtree.planner import build  # noqa: E402
    from lqrtree.systems import get_system  # noqa: E402
    from lqrtree.planner import build_options



    def paper_cell(system: str, verifier: str):
        paper = PAPER.get((system, verifier))
        return dict(zip(("samples", "nodes", "planning_time"), paper)) if paper else None


    def figures(b: dict, e: dict) -> dict:
        """A cell's figures from a build report and an evaluation (both as JSON dicts)."""
        tb = b["time_breakdown_s"]
        return dict(samples=b["samples"], nodes=b["nodes"], converged=b["converged"],
                    wall_time_s=b["wall_time_s"], trajopt_share=tb["trajopt"] / b["wall_time_s"],
                    verify_share=tb["verify"] / b["wall_time_s"], success_fraction=e["success_fraction"],
                    in_funnel_fraction=e["in_funnel_fraction"],
                    in_funnel_success_fraction=e["in_funnel_success_fraction"],
                    root_only_success_fraction=e["root_only_success_fraction"], eval_samples=e["samples"])


    rows = []
    for path in a.imports:
        import json
        with open(path) as fh:
            d = json.load(fh)
        b, e = d["build"], d["evaluate"]
        rows.append({"system": b["system"], "verifier": b["verifier"], "seed": b["seed"],
                     "max_iter": d.get("max_iter", 500), "commit": d.get("commit"),
                     "time_limit_s": d.get("time_limit_s"), "source": os.path.basename(path),
                     "paper": paper_cell(b["system"], b["verifier"]), **figures(b, e)})
    for system in (a.systems.split(",") if not (a.imports or a.render or a.soundness) else []):
        for verifier in a.verifiers.split(","):
            row = {"system": system, "verifier": verifier, "seed": a.seed, "max_iter": max_iter,
                   "commit": git_rev(), "time_limit_s": a.time_limit, "workers": a.workers}
            row["paper"] = paper_cell(system, verifier)
            t0 = time.perf_counter()
            try:
                sys_ = get_system(system)
                tree, rep = build(sys_, build_options(sys_, verifier=verifier, seed=a.seed, max_iter=max_iter,
                                                           # Table I's cells are the paper's S-shaped funnels
                                                           funnels="riccati" if sys_.hybrid else None,
                                                           time_limit_s=a.time_limit, workers=a.workers))
                out = os.path.join("out", "table1", f"{system}_{verifier}")
                os.makedirs(out, exist_ok=True)
                tree.save(os.path.join(out, "tree.npz"))
                row.update(figures(rep.to_json(), evaluate(tree, samples, 0)))
            except (NotImplementedError, RuntimeError, ValueError) as exc:
                row.update(samples=None, nodes=None, wall_time_s=time.perf_counter() - t0, trajopt_share=None,
                           verify_share=None, success_fraction=None, in_funnel_success_fraction=None,
                           not_run=f"{type(exc).__name__}: {exc}")
            rows.append(row)
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if k != "paper"}, flush=True)

    if a.soundness:
        import glob
        import json
        from lqrtree.tree import load
        with open(os.path.join(RESULTS, "table1.json")) as fh:
            rows = json.load(fh)
        a.merge = False
        trees = {}
        for path in sorted(glob.glob("out/table1/*/tree.npz") + glob.glob("out/bench/*/tree.npz")):
            t = load(path)
            br = t.meta.get("build_report", {})
            trees.setdefault((t.system.name, br.get("verifier"), br.get("samples"), br.get("nodes")), (path, t))
        drawn_now = {}
        for r in rows:
            if r["system"] not in a.systems.split(",") or r["verifier"] not in a.verifiers.split(","):
                continue                     # --systems / --verifiers pick the cells to draw for
            key = (r["system"], r["verifier"], r.get("samples"), r.get("nodes"))
            hit = trees.get(key)
            if hit is None:
                drawn_now[key] = {"not_run": "tree not kept"}
                continue
            e = evaluate(hit[1], 1000, 0, inside=True)
            drawn_now[key] = {"samples": e["samples"], "success_fraction": e["in_funnel_success_fraction"],
                              "root_only_success_fraction": e["root_only_success_fraction"],
                              "tree": hit[0], "commit": git_rev()}
            print(r["system"], r["verifier"], drawn_now[key], flush=True)

    name = "table1_quick" if a.quick else "table1"
    # cells run by separate processes side by side merge one at a time
    lock = open(os.path.join(RESULTS, ".table1.lock"), "w")
    fcntl.flock(lock, fcntl.LOCK_EX)
    if a.merge and not a.quick and os.path.exists(os.path.join(RESULTS, "table1.json")):
        import json
        with open(os.path.join(RESULTS, "table1.json")) as fh:
            old = json.load(fh)
        done = {(r["system"], r["verifier"]) for r in rows}
        order = [(sy, v) for sy in ("pendulum", "cart-pole", "compass-gait") for v in ("sos", "simulation", "sampling")]
        rows = sorted([r for r in old if (r["system"], r["verifier"]) not in done] + rows,
                      key=lambda r: order.index((r["system"], r["verifier"])) if (r["system"], r["verifier"]) in order else 99)
    if a.soundness:
        # cells may have been rebuilt beside this run: attach the draws to the table as it is now
        with open(os.path.join(RESULTS, "table1.json")) as fh:
            rows = json.load(fh)
        for r in rows:
            fd = drawn_now.get((r["system"], r["verifier"], r.get("samples"), r.get("nodes")))
            if fd is not None and ("success_fraction" in fd or "funnel_draw" not in r):
                r["funnel_draw"] = fd
    write_json(f"{name}.json", rows if not a.quick else {"rows": rows, "machine": machine(), "commit": git_rev()})
    fmt = lambda v, f="{:.3f}": "—" if v is None else (f.format(v) if isinstance(v, float) else str(v))  # noqa: E731
    lines = [f"# Table I ({'quick check, MAXITER 40' if a.quick else 'MAXITER 500'}; seed {a.seed})", "",
             "A build stopped by its time limit before MAXITER consecutive covered-or-failed samples says "
             "'no' under converged.", "",
             "'in-funnel success' is over the evaluation's states that lie in a funnel (how many: the "
             "JSON's in_funnel_fraction); 'drawn in funnels' draws 1000 states inside the funnels "
             "themselves (`evaluate --inside`), with the goal's controller alone from the same states "
             "after the slash.", "",
             "| system | verifier | samples | nodes | converged | planning time | trajopt share | verify share | success | in-funnel success | drawn in funnels: tree / goal alone | goal alone | paper (samples / nodes / time) | commit |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    def drawn(r):
        fd = r.get("funnel_draw") or {}
        if "success_fraction" not in fd:
            return "—"
        return f"{fmt(fd['success_fraction'])} / {fmt(fd['root_only_success_fraction'])}"


    for r in rows:
        p = r["paper"]
        paper = f"{p['samples']} / {p['nodes']} / {p['planning_time']}" if p else "—"
        t = "—" if r.get("not_run") else f"{r['wall_time_s']:.0f} s"
        conv = "—" if r.get("converged") is None else ("yes" if r["converged"] else "no")
        lines.append(f"| {r['system']} | {r['verifier']} | {fmt(r['samples'])} | {fmt(r['nodes'])} | {conv} | {t} | "
                     f"{fmt(r['trajopt_share'], '{:.0%}')} | {fmt(r['verify_share'], '{:.0%}')} | "
                     f"{fmt(r['success_fraction'])} | {fmt(r['in_funnel_success_fraction'])} | {drawn(r)} | "
                     f"{fmt(r.get('root_only_success_fraction'))} | {paper} | {r.get('commit', '—')} |")
    notes = [f"- {r['system']} / {r['verifier']}: {r['not_run']}" for r in rows if r.get("not_run")]
    notes += [f"- {r['system']} / {r['verifier']}: evaluated on {r['eval_samples']} states"
              for r in rows if r.get("eval_samples") not in (None, samples)]
    notes += [f"- {r['system']} / {r['verifier']}: built with {r['workers']} workers (its trajopt and verify "
              f"shares are of the workers' time over the wall time, up to {100 * r['workers']} %)"
              for r in rows if (r.get("workers") or 1) > 1]
    if notes:
        lines += ["", "Notes:"] + notes
    with open(os.path.join(RESULTS, f"{name}.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    fcntl.flock(lock, fcntl.LOCK_UN)
    print("\n".join(lines))


# build workers (--workers > 1, forkserver) import this file: the run must not start again there
if __name__ == "__main__":
    main()
