"""The walker's ceiling (issue 11 item 5): the share of the evaluation region from which a hybrid
trajectory into the gait exists and its TVLQR, run on the true dynamics, reaches the gait.

    .venv/bin/python benchmarks/ceiling.py [--samples 120] [--seed 0] [--time-limit 60]
        [--tree DIR] [--workers 2] [--json benchmarks/results/ceiling.json]
        [--anchors 0,-0.15,0.15] [--max-strikes 3] [--restarts 3] [--solve-timeout 20]
        [--only-failed benchmarks/results/ceiling.json] [--foot-rule]

The states are those of `lqrtree evaluate DIR --samples N --seed S` (the same region draw).  From
each, hybrid collocation (`lqrtree.trajopt.collocate`, the walker's collocation defaults and one
retry from a straight-line guess with random inputs) to the gait's state a lead L ahead of the
state's nearest phase (least V of the gait's funnel), through the heel strikes the gait makes in
that lead (at most two), the gait's own motion offset by the state's deviation as the first
guess, for every lead in --leads within --time-limit seconds per state.  A stronger search counts the
leads from further phases too (--anchors: the nearest phase shifted by these seconds, each with
its own guess), lets a trajectory pass more strikes (--max-strikes) and retries more
(--restarts), keeps the swing foot above the ground in front at the knots (--foot-rule); --only-failed searches again only from the states an earlier run did not recover.  Every trajectory found is
then stabilised by TVLQR (final cost: the gait's funnel form at the target, as the planner's
branches) and run from its state on the true dynamics under the tree policy, the branch tracked
to its end and the gait's controller after it; the state counts when one of its trajectories
passes `lqrtree evaluate`'s success test (>= 10 steps, no fall, inside the cycle's core).  This is
a lower bound on what any policy recovers, printed next to the gait's controller alone
(root_only) and, with --tree, the tree's success on the same states.  Without --tree the gait is
made as `lqrtree build compass-gait --seed 0` makes it (about a minute).
"""
import argparse
import os
import sys
import time
from dataclasses import replace
from itertools import product

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import RESULTS, git_rev, machine, write_json  # noqa: E402

from lqrtree.control import tvlqr  # noqa: E402
from lqrtree.evaluation import success, rollouts  # noqa: E402
from lqrtree.planner import advance, snapshot, tree_guess, goal_tree  # noqa: E402
from lqrtree.policy import BatchPolicy  # noqa: E402
from lqrtree.closedloop.simulation import simulate  # noqa: E402
from lqrtree.trajopt import CollocationOptions, collocate  # noqa: E402
from lqrtree.tree import Tree, load  # noqa: E402
from lqrtree.planner import build_options  # noqa: E402
from lqrtree.evaluation import region_states as evaluation_region_states  # noqa: E402

LEADS = (0.3, 0.6, 0.9, 1.3, 1.8)


region_states = evaluation_region_states       # the states `lqrtree evaluate --samples N --seed S` draws


def goal_only(tree: Tree) -> Tree:
    """The tree's goal: the gait's pieces (node 0), its funnel and its core."""
    return Tree(tree.system, meta=dict(tree.meta), goal=tree.goal)


def forward_strikes(prog, z, lay, clearance: float = 0.05):
    """Each strike with the swing leg in front, th_sw <= th_st - clearance (the walker's
    ``guard_active``, which the simulator and Drake's witness function require of a strike and
    ``collocate`` does not constrain).  Without it, 22 of the 94 trajectories found from the 60
    states of seed 0 "struck" with the swing leg behind (the walker stepping backwards), which
    the true dynamics never do: all 22 rollouts fell, and all 72 others reached the gait."""
    for xi in lay.x_idx[:-1]:
        prog.AddLinearConstraint(np.array([[1.0, -1.0]]), [-np.inf], [-clearance], z[xi[-1][:2]])


def foot_above_ground(prog, z, lay):
    """At every knot but a segment's first and a strike's, the swing foot not below the ground in front
    (``CompassGait.fall`` since 90751d2; flat ground): th_st <= |th_sw|, written C^1 as
    th_sw^2 - max(th_st, 0)^2 >= 0.  Knots only: a crossing between two knots is not seen."""
    def fun(x):
        st = x[1] if x[1] > 0 else 0.0 * x[1]
        return np.array([x[0] * x[0] - st * st])
    for s, xi in enumerate(lay.x_idx):
        last = len(xi) - (1 if s < len(lay.x_idx) - 1 else 0)     # a strike's knot is on the guard
        for k in range(1, last):
            prog.AddConstraint(fun, [0.0], [np.inf], z[xi[k][:2]])


def both(*adders):
    def add(prog, z, lay):
        for f in adders:
            f(prog, z, lay)
    return add


def anchor_rows(goal: Tree, links, j: int, offsets) -> list[int]:
    """The gait's rows ``offsets`` seconds after row j (before, for negative ones), around the
    cycle: the phases a search starts its guess from besides the nearest one."""
    a, b = int(links.offsets[0]), int(links.offsets[1])
    t = links.t[a:b]
    period = t[-1] - t[0]
    rows = []
    for off in offsets:
        tau = t[0] + (links.t[j] - t[0] + off) % period
        rows.append(a + int(np.argmin(np.abs(t - tau))))
    return rows


def plan(goal: Tree, x: np.ndarray, leads, time_limit: float, seed, restarts: int = 1,
         backward: bool = False, anchors=(0.0,), max_strikes: int = 2,
         solve_timeout: float | None = None, foot_rule: bool = False) -> list[dict]:
    """Every lead's hybrid collocation from x into the gait (``restarts`` more tries from random
    guesses after a failure; time_limit seconds for all; ``backward``: strikes with the swing leg
    behind allowed), the lead counted from the state's nearest phase shifted by each of
    ``anchors`` seconds, through at most ``max_strikes`` strikes: one record per target tried,
    with the TVLQR along the trajectory (``sols``) where one was found."""
    sys_ = goal.system
    links = snapshot(goal).links
    j = goal.nearest(x)
    co = replace(CollocationOptions(**sys_.collocation_defaults), retries=restarts)
    if solve_timeout:
        co = replace(co, timeout_s=solve_timeout)
    rng = np.random.default_rng(seed)
    t_end = time.perf_counter() + time_limit
    out, tried = [], set()
    for (anchor, j0), lead in product(zip(anchors, anchor_rows(goal, links, j, anchors)), leads):
        target, path, strikes = advance(links, j0, lead, max_impacts=max_strikes)
        left = t_end - time.perf_counter()
        if target in tried or left <= 0:
            continue
        tried.add(target)
        res = collocate(sys_, x, links.x0[target], impacts=strikes, rng=rng,
                        options=replace(co, timeout_s=min(co.timeout_s, left)),
                        guess=tree_guess(sys_, links, path, x),
                        extra_constraints=both(*(() if backward else (forward_strikes,)),
                                               *((foot_above_ground,) if foot_rule else ())))
        segs = res.trajectory.segments if res.success else []
        out.append({"lead": lead, "anchor": anchor, "strikes": strikes, "target": int(target),
                    "status": res.status, "solve_s": round(res.wall_time_s, 2),
                    "forward": bool(all(sys_.guard_active(g.x[-1]) for g in segs[:-1])),
                    "sols": tvlqr(sys_, res.trajectory, links.cost[target]) if res.success else None})
    return out


def branch_rollouts(goal: Tree, X: np.ndarray, cands: list[tuple[int, dict]]) -> np.ndarray:
    """Success per candidate (state index, trajectory): one tree = the goal plus every branch (no
    funnel of their own, so no closed loop looks them up), each closed loop started on its own
    branch, tracking it to the end and the gait's controller after it, in one batched rollout."""
    if not cands:
        return np.zeros(0, dtype=bool)
    tree = goal.copy()
    starts = []
    for _, c in cands:
        starts.append(sum(len(p.sol.t) for p in tree.pieces))        # the branch's first row
        tree.add_node(c["sols"], [np.zeros(len(s.t)) for s in c["sols"]], c["target"],
                      impacts=[True] * (len(c["sols"]) - 1))
    pol = BatchPolicy(tree, relookup=False)
    pol.reset(len(cands))
    pol.start_at(np.array(starts))
    X0 = X[[i for i, _ in cands]]
    roll = simulate(tree.system, pol, X0, tree.horizon(), tree.system.control_dt)
    return success(tree, roll)


def ceiling(goal: Tree, X: np.ndarray, leads=LEADS, time_limit: float = 60.0, seed: int = 0,
            workers: int = 1, restarts: int = 1, backward: bool = False, anchors=(0.0,),
            max_strikes: int = 2, solve_timeout: float | None = None, foot_rule: bool = False) -> dict:
    """Per state: whether a trajectory was found, whether one's rollout succeeded, and the lead and
    strikes of the shortest such one (feasible: *_lead / *_strikes; successful: ok_*)."""
    from lqrtree.parallel import make_executor
    t0 = time.perf_counter()
    pool = make_executor(workers)
    try:
        tries = pool.map(plan, [(goal, x, leads, time_limit, [seed, i], restarts, backward,
                                  anchors, max_strikes, solve_timeout, foot_rule)
                                 for i, x in enumerate(X)])
    finally:
        pool.close()
    t_plan = time.perf_counter() - t0
    cands = [(i, c) for i, f in enumerate(tries) for c in f if c["sols"] is not None]
    for (_, c), good in zip(cands, branch_rollouts(goal, X, cands)):
        c["rollout_ok"] = bool(good)
    rows = []
    for f in tries:
        found = [c for c in f if c["sols"] is not None]
        good = [c for c in found if c["rollout_ok"]]
        rows.append({"feasible": bool(found), "success": bool(good), "trajectories": len(found),
                     "lead": found[0]["lead"] if found else None,
                     "strikes": found[0]["strikes"] if found else None,
                     "ok_lead": good[0]["lead"] if good else None,
                     "ok_strikes": good[0]["strikes"] if good else None,
                     "tries": [{k: v for k, v in c.items() if k != "sols"} for c in f]})
    return {"states": rows, "plan_s": t_plan, "rollout_s": time.perf_counter() - t0 - t_plan}


def split(rows, key_on: str, key: str, values) -> dict:
    return {str(v): sum(1 for r in rows if r[key_on] and r[key] == v) for v in values}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0, help="the evaluation seed (evaluate --seed)")
    ap.add_argument("--time-limit", type=float, default=60.0, help="collocation seconds per state")
    ap.add_argument("--leads", default=",".join(map(str, LEADS)), help="leads [s], comma-separated")
    ap.add_argument("--tree", metavar="DIR", help="a walker's tree: its gait, and its success too")
    ap.add_argument("--restarts", type=int, default=1, help="tries from random guesses after a failed solve")
    ap.add_argument("--backward-strikes", action="store_true",
                    help="let collocation strike with the swing leg behind (as the issue's figures)")
    ap.add_argument("--anchors", default="0",
                    help="phase offsets [s] of the rows the leads count from, comma-separated "
                         "(0: the state's nearest phase)")
    ap.add_argument("--max-strikes", type=int, default=2, help="heel strikes a trajectory may pass")
    ap.add_argument("--solve-timeout", type=float, default=None,
                    help="seconds per solve (default: the walker's collocation default)")
    ap.add_argument("--only-failed", metavar="JSON",
                    help="a previous run's figures on the same states: search again only from the "
                         "states it did not recover, and count its recovered ones in")
    ap.add_argument("--foot-rule", action="store_true",
                    help="collocation keeps the swing foot above the ground in front at its knots")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", metavar="FILE", help="write the figures (e.g. benchmarks/results/ceiling.json)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    commit = git_rev()
    leads = tuple(float(v) for v in a.leads.split(","))
    if a.tree:
        tree = load(a.tree)
        goal = goal_only(tree)
    else:
        from lqrtree.systems import get_system
        sys_ = get_system("compass-gait")
        opts = build_options(sys_, seed=0)
        tree, goal = None, goal_tree(sys_, opts, np.random.default_rng([opts.seed, 2**31]))
    if goal.pieces[0].stationary:
        raise SystemExit("ceiling.py measures a walker's tree (a limit-cycle goal)")
    t_goal = time.perf_counter() - t0
    X = region_states(goal.system, a.samples, a.seed)
    anchors = tuple(float(v) for v in a.anchors.split(","))
    todo = np.arange(len(X))
    rows = [None] * len(X)
    if a.only_failed:
        import json
        with open(a.only_failed) as fh:
            prev = json.load(fh)["per_state"]
        if len(prev) != len(X) or not np.allclose([r["x0"] for r in prev], X):
            raise SystemExit(f"{a.only_failed} holds other states than --samples {a.samples} "
                             f"--seed {a.seed}")
        rows = [{k: v for k, v in r.items() if k != "x0"} if r["success"] else None for r in prev]
        todo = np.array([i for i, r in enumerate(rows) if r is None], dtype=int)
        print(f"searching again from the {len(todo)} states {a.only_failed} did not recover")
    res = ceiling(goal, X[todo], leads, a.time_limit, a.seed, a.workers, a.restarts,
                  a.backward_strikes, anchors, a.max_strikes, a.solve_timeout, a.foot_rule)
    for i, r in zip(todo, res["states"]):
        rows[i] = r
    t = time.perf_counter()
    root = success(tree or goal, rollouts(tree or goal, X, root_only=True))
    ok_tree = success(tree, rollouts(tree, X)) if tree else None
    t_eval = time.perf_counter() - t
    feas = np.array([r["feasible"] for r in rows])
    succ = np.array([r["success"] for r in rows])
    N = len(rows)
    fig = {
        "system": goal.system.name, "samples": N, "seed": a.seed, "leads_s": list(leads),
        "time_limit_s": a.time_limit, "restarts": a.restarts, "anchors_s": list(anchors),
        "max_strikes": a.max_strikes, "solve_timeout_s": a.solve_timeout,
        "only_failed": a.only_failed, "searched": len(todo),
        "backward_strikes": a.backward_strikes, "foot_rule": a.foot_rule, "workers": a.workers, "tree": a.tree,
        "feasible_fraction": feas.mean(), "ceiling_fraction": succ.mean(),
        "root_only_success_fraction": root.mean(),
        "tree_success_fraction": ok_tree.mean() if tree else None,
        "ceiling_or_root_fraction": (succ | root).mean(),
        "feasible_by_strikes": split(rows, "feasible", "strikes", range(a.max_strikes + 1)),
        "feasible_by_lead": split(rows, "feasible", "lead", leads),
        "success_by_strikes": split(rows, "success", "ok_strikes", range(a.max_strikes + 1)),
        "success_by_lead": split(rows, "success", "ok_lead", leads),
        "trajectories_found": sum(r["trajectories"] for r in rows),
        "backward_trajectories": sum(not t["forward"] for r in rows for t in r["tries"]),
        "solves_timed_out": sum("timed out" in t["status"] for r in rows for t in r["tries"]),
        "time_s": {"goal": t_goal, "plan": res["plan_s"], "rollouts": res["rollout_s"],
                   "root_and_tree": t_eval, "total": time.perf_counter() - t0},
    }
    print(f"ceiling of {fig['system']}: {N} states of `evaluate --seed {a.seed}`'s region draw, "
          f"leads {', '.join(map(str, leads))} s from phases {', '.join(map(str, anchors))} s on, "
          f"<= {a.max_strikes} strikes, {a.time_limit:g} s per state, {a.workers} worker(s)"
          + (f"; {len(todo)} searched again, the rest from {a.only_failed}" if a.only_failed else ""))
    print(f"  feasible trajectory      {feas.mean():.3f} ({feas.sum()}/{N}); by strikes "
          f"{'/'.join(fig['feasible_by_strikes'])} {'/'.join(map(str, fig['feasible_by_strikes'].values()))}; shortest lead {fig['feasible_by_lead']}"
          .replace("'", ""))
    print(f"  rollout succeeds         {succ.mean():.3f} ({succ.sum()}/{N}); by strikes "
          f"{'/'.join(fig['success_by_strikes'])} {'/'.join(map(str, fig['success_by_strikes'].values()))}; shortest lead {fig['success_by_lead']}"
          .replace("'", ""))
    print(f"  gait controller alone    {root.mean():.3f} ({root.sum()}/{N})")
    if tree:
        print(f"  tree ({a.tree})  {ok_tree.mean():.3f} ({ok_tree.sum()}/{N})")
    print(f"  ceiling or gait ctrl.    {fig['ceiling_or_root_fraction']:.3f}; "
          f"{fig['trajectories_found']} trajectories found "
          f"({fig['backward_trajectories']} striking backwards), {fig['solves_timed_out']} solves timed out")
    print("  time [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in fig["time_s"].items()))
    if a.json:
        fig.update(per_state=[dict(r, x0=x.tolist()) for r, x in zip(rows, X)], commit=commit,
                   machine=machine())
        write_json(os.path.relpath(os.path.abspath(a.json), RESULTS), fig)
        print("wrote", a.json)


# worker processes (--workers > 1, forkserver) import this file: the run must not start again there
if __name__ == "__main__":
    main()
