"""lqrtree's hot components side by side with their pydrake peers, from one run (issue 12, item 4).

    PYTHONPATH=. .venv/bin/python benchmarks/components.py [--only colloc,tvlqr,hybrid,policy,trees]

- collocation: ``lqrtree.trajopt.collocate`` against pydrake's ``DirectCollocation`` on the
  pendulum swing-up from rest (21 and 41 knots, SNOPT, the same cost  integral 15 u^2 dt + T,
  |u| <= 3, duration in [0.2, 4] s, uniform knots, the same SNOPT tolerances; collocate also sets
  its "Hessian updates" 40 and "Verify level" -1, Drake's run keeps SNOPT's defaults there), 5
  solves each, interleaved; ours from its default guess (straight line, random inputs, one SNOPT
  try: no retry, no IPOPT fall-back) and from a zero-input straight line; Drake's from the
  straight line (its time is the Solve; ours includes building the program, ~1.5 ms);
- TVLQR: ``lqrtree.control.tvlqr`` against ``FiniteHorizonLinearQuadraticRegulator`` (PendulumPlant)
  on the 21-knot swing-up, final cost the goal's LQR S: time, and S(0) against Drake's at accuracy
  1e-10; ours at its default (4 grid rows per knot interval, 2 RK4 steps per row), with 1 step
  per row (the default before) and with 8 rows of 1 step;
- hybrid rollouts: ``lqrtree.closedloop.simulate`` of the compass gait under its gait's TVLQR
  (``BatchPolicy``, many states at once) against Drake's ``Simulator`` on pydrake's ``CompassGait``
  running the same controller (``TreeController``, zero-order hold at 5 ms) from the same states;
  simulated seconds per wall second, impacts, states after 5 steps;
- the policy call on a 500-node pendulum tree (benchmarks/control_call.py's measurement);
- tree builds: ``lqrtree build pendulum`` and ``lqrtree build cart-pole`` with their defaults.

Every numerical thread pool is pinned to one thread (as builds pin theirs, lqrtree.parallel):
on this 2-core machine a free OpenBLAS pool doubled our 41-knot collocation's time under load.
The load average is printed with each figure; ratios come from repetitions interleaved in one run.
"""
import os

from lqrtree.parallel import THREAD_VARS

os.environ.update({v: "1" for v in THREAD_VARS})       # before numpy loads

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.systems import get_system  # noqa: E402

X_REST, X_UP = np.zeros(2), np.array([np.pi, 0.0])
SNOPT = {"Major iterations limit": 300, "Major feasibility tolerance": 1e-6,
         "Major optimality tolerance": 1e-4}          # collocate's own SNOPT settings


def load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def med(v):
    return float(np.median(v))


# ---- collocation -----------------------------------------------------------------------------
def drake_dircol(N: int):
    from pydrake.examples import PendulumPlant
    from pydrake.planning import DirectCollocation
    from pydrake.solvers import SnoptSolver, SolverOptions
    from pydrake.trajectories import PiecewisePolynomial
    plant = PendulumPlant()
    lo, hi = 0.2, 4.0
    dc = DirectCollocation(plant, plant.CreateDefaultContext(), num_time_samples=N,
                           minimum_time_step=lo / (N - 1), maximum_time_step=hi / (N - 1))
    prog = dc.prog()
    dc.AddEqualTimeIntervalsConstraints()
    dc.AddDurationBounds(lo, hi)
    u = dc.input()
    dc.AddConstraintToAllKnotPoints(u[0] <= 3.0)
    dc.AddConstraintToAllKnotPoints(u[0] >= -3.0)
    prog.AddBoundingBoxConstraint(X_REST, X_REST, dc.initial_state())
    prog.AddBoundingBoxConstraint(X_UP, X_UP, dc.final_state())
    dc.AddRunningCost(15.0 * u[0] ** 2)               # trapezoidal, as ours
    dc.AddFinalCost(dc.time())
    dc.SetInitialTrajectory(PiecewisePolynomial(), PiecewisePolynomial.FirstOrderHold(
        [0.0, 0.5 * (lo + hi)], np.column_stack([X_REST, X_UP])))
    solver, so = SnoptSolver(), SolverOptions()
    for k, v in SNOPT.items():
        so.SetOption(solver.solver_id(), k, v)
    t0 = time.perf_counter()
    res = solver.Solve(prog, None, so)
    return time.perf_counter() - t0, bool(res.is_success()), float(res.get_optimal_cost())


def ours_collocate(N: int, seed: int, guess_input_scale: float | None = None, retries: int = 0):
    from lqrtree.planner import build_options
    from lqrtree.trajopt import collocate
    pend = get_system("pendulum")
    opt = build_options(pend).collocation            # the pendulum's documented options ...
    opt.knots, opt.retries, opt.fallback = N, retries, False   # SNOPT only; retries=0: the first guess
    if guess_input_scale is not None:
        opt.guess_input_scale = guess_input_scale
    t0 = time.perf_counter()
    r = collocate(pend, X_REST, X_UP, options=opt, rng=np.random.default_rng(seed))
    return time.perf_counter() - t0, bool(r.success), float(r.cost), r


def bench_collocation(reps: int = 5) -> dict:
    out = {}
    # one untimed solve of each first: the first collocate of a process loads numba's compiled
    # kernels (~0.2 s, once), which is not a solve's time
    ours_collocate(21, 0)
    drake_dircol(21)
    for N in (21, 41):
        rows = {"drake": [], "ours_default_guess": [], "ours_zero_input_guess": [], "ours_with_its_retry": []}
        for k in range(reps):                          # interleaved
            rows["drake"].append(drake_dircol(N))
            rows["ours_default_guess"].append(ours_collocate(N, k)[:3])
            rows["ours_zero_input_guess"].append(ours_collocate(N, k, 0.0)[:3])
            rows["ours_with_its_retry"].append(ours_collocate(N, k, retries=1)[:3])
        fig = {}
        for name, r in rows.items():
            t = [x[0] for x in r]
            fig[name] = {"median_s": med(t), "times_s": t, "successes": sum(x[1] for x in r), "solves": reps,
                         "costs": [x[2] for x in r]}
        for name in ("ours_default_guess", "ours_zero_input_guess", "ours_with_its_retry"):
            fig[name]["median_over_drake"] = fig[name]["median_s"] / fig["drake"]["median_s"]
        fig["load"] = load()
        out[f"knots_{N}"] = fig
        print(f"collocation, pendulum swing-up, {N} knots, SNOPT, {reps} solves each ({fig['load']}):")
        for name in rows:
            f = fig[name]
            ratio = f" = {f['median_over_drake']:.2f} x Drake's" if "median_over_drake" in f else ""
            cost = np.nanmedian(f["costs"]) if f["successes"] else float("nan")
            print(f"  {name:22s} median {f['median_s']:.3f} s{ratio}, {f['successes']} of {reps} succeed, "
                  f"cost {cost:.4f}")
    return out


# ---- TVLQR -----------------------------------------------------------------------------------
def bench_tvlqr(reps: int = 5) -> dict:
    from pydrake.examples import PendulumPlant
    from pydrake.systems.controllers import (FiniteHorizonLinearQuadraticRegulator,
                                             FiniteHorizonLinearQuadraticRegulatorOptions)
    from pydrake.trajectories import PiecewisePolynomial
    from lqrtree.control import lqr, tvlqr
    pend = get_system("pendulum")
    _, ok, _, r = ours_collocate(21, 0, 0.0)
    assert ok, r.status
    traj = r.trajectory
    seg = traj.segments[0]
    _, Sf = lqr(pend, pend.x_goal, pend.u_goal)
    plant = PendulumPlant()
    ctx = plant.CreateDefaultContext()
    plant.get_input_port(0).FixValue(ctx, [0.0])

    def drake(accuracy=None):
        o = FiniteHorizonLinearQuadraticRegulatorOptions()
        o.Qf = Sf
        o.x0 = PiecewisePolynomial.CubicHermite(seg.t, seg.x.T, seg.xdot.T)   # our interpolant
        o.u0 = PiecewisePolynomial.FirstOrderHold(seg.t, seg.u.T)
        if accuracy is not None:
            o.simulator_config.accuracy = accuracy
        t0 = time.perf_counter()
        res = FiniteHorizonLinearQuadraticRegulator(plant, ctx, seg.t0, seg.tf, pend.Q, pend.R, o)
        return time.perf_counter() - t0, np.array(res.S.value(seg.t0))

    def ours(substeps, inner=None):
        kw = {} if inner is None else {"inner": inner}
        t0 = time.perf_counter()
        sols = tvlqr(pend, traj, Sf, substeps=substeps, **kw)
        return time.perf_counter() - t0, sols[0].S[0]

    _, S_ref = drake(1e-10)
    # the default: 4 grid rows per knot interval, INNER_STEPS RK4 steps per grid step; one step
    # per grid step (the default before) and a grid of 8 rows for comparison
    runs = {"drake_default_accuracy": [], "ours_substeps_4": [], "ours_substeps_4_inner_1": [],
            "ours_substeps_8_inner_1": []}
    for _ in range(reps):
        runs["drake_default_accuracy"].append(drake())
        runs["ours_substeps_4"].append(ours(4))
        runs["ours_substeps_4_inner_1"].append(ours(4, 1))
        runs["ours_substeps_8_inner_1"].append(ours(8, 1))
    from lqrtree.control.tvlqr import INNER_STEPS
    fig = {"nominal": f"swing-up, 21 knots, {seg.tf - seg.t0:.3f} s", "inner_steps_default": INNER_STEPS,
           "load": load()}
    for name, rr in runs.items():
        S0 = rr[0][1]
        fig[name] = {"median_s": med([x[0] for x in rr]),
                     "S0_rel_err_vs_drake_1e-10": float(np.linalg.norm(S0 - S_ref) / np.linalg.norm(S_ref))}
    for name in ("ours_substeps_4", "ours_substeps_4_inner_1", "ours_substeps_8_inner_1"):
        fig[name]["median_over_drake"] = fig[name]["median_s"] / fig["drake_default_accuracy"]["median_s"]
    print(f"TVLQR, pendulum {fig['nominal']}, {reps} runs each ({fig['load']}):")
    for name in runs:
        f = fig[name]
        ratio = f" = {f['median_over_drake']:.3f} x Drake's" if "median_over_drake" in f else ""
        print(f"  {name:24s} median {f['median_s'] * 1e3:.1f} ms{ratio}; S(0) vs Drake at accuracy 1e-10: "
              f"relative {f['S0_rel_err_vs_drake_1e-10']:.1e}")
    return fig


# ---- hybrid rollouts -------------------------------------------------------------------------
def bench_hybrid(batch: int = 1024, drake_states: int = 8, reps: int = 2, steps: int = 5) -> dict:
    from lqrtree.interop import drake_compass_gait
    from lqrtree.goal import CycleGoal
    from lqrtree.tree import Tree
    from lqrtree.goal.gait import find_limit_cycle
    from lqrtree.goal.riccati import periodic_tvlqr
    from lqrtree.policy import BatchPolicy
    from lqrtree.closedloop.simulation import simulate
    w = get_system("compass-gait")
    cyc = find_limit_cycle(w)
    sol, _ = periodic_tvlqr(w, cyc)
    tree = Tree(w, goal=CycleGoal(sol, np.full(len(sol.t), 1e9), None))    # the gait's TVLQR, unbounded funnel
    dt = 0.005
    duration = round((steps + 0.5) * cyc.period / dt) * dt   # 5 strikes, then half a step
    rng = np.random.default_rng(0)
    X0 = sol.x0[0] + rng.uniform(-1, 1, (batch, 4)) * np.array([0.005, 0.005, 0.05, 0.05])

    def ours(compiled=True):
        import lqrtree.closedloop.simulation as simulation
        kernel = simulation.rk4_kernel
        if not compiled:
            simulation.rk4_kernel = lambda sys_: None       # the numpy RK4 (before lqrtree.kernels)
        pol = BatchPolicy(tree)            # the first call looks the state up, as TreeController's
        pol.reset(batch)
        t0 = time.perf_counter()
        roll = simulate(w, pol, X0, duration, dt)
        t = time.perf_counter() - t0
        simulation.rk4_kernel = kernel
        return t, roll

    def drake_one(x0):
        ctrl = tree.controller()
        ctrl.reset()
        log = {"ctrl_s": 0.0, "impacts": 0, "toe": None}

        def control(t, x):
            toe = cg_ctx.get_discrete_state(0).get_value()[0]
            log["impacts"] += log["toe"] is not None and toe != log["toe"]
            log["toe"] = toe
            t0 = time.perf_counter()
            u = ctrl(t, x)
            log["ctrl_s"] += time.perf_counter() - t0
            return u

        sim, cg_ctx = drake_compass_gait(w, control, dt)
        ctx = sim.get_mutable_context()
        cg_ctx.SetContinuousState(w.to_drake_state(x0))
        t0 = time.perf_counter()
        sim.AdvanceTo(duration)
        log["t"] = ctx.get_time()
        wall = time.perf_counter() - t0
        toe = cg_ctx.get_discrete_state(0).get_value()[0]      # a strike after the last update
        log["impacts"] += log["toe"] is not None and toe != log["toe"]
        x_end = w.from_drake_state(cg_ctx.get_continuous_state_vector().CopyToVector())
        return wall, log["ctrl_s"], log["impacts"], x_end

    from lqrtree.kernels import available
    t_ours, t_numpy, t_drake, t_ctrl, dk = [], [], [], [], []
    simulate(w, lambda t, X: np.zeros((len(X), 1)), X0[:2], 0.1, dt)     # numba's cache loaded
    for r in range(reps):                                      # interleaved
        t, roll = ours()
        t_ours.append(t)
        t_np, roll_np = ours(compiled=False)
        t_numpy.append(t_np)
        for i in range(drake_states):
            d = drake_one(X0[i])
            t_drake.append(d[0])
            t_ctrl.append(d[1])
            if r == 0:
                dk.append(d)
    rate_ours = batch * duration / med(t_ours)
    rate_numpy = batch * duration / med(t_numpy)
    numpy_gap = float(np.max(np.abs(roll.x - roll_np.x)))
    rate_drake = duration / med(t_drake)
    gap = [float(np.max(np.abs(w.wrap(d[3] - roll.x[i, -1])))) for i, d in enumerate(dk)]
    same_impacts = sum(int(d[2]) == int(roll.impacts[i]) for i, d in enumerate(dk))
    fig = {"batch": batch, "drake_states": drake_states, "duration_s": duration, "dt": dt,
           "numba": available(), "ours_wall_s": t_ours, "ours_sim_s_per_wall_s": rate_ours,
           "ours_numpy_rk4_wall_s": t_numpy, "ours_numpy_rk4_sim_s_per_wall_s": rate_numpy,
           "compiled_over_numpy": rate_ours / rate_numpy, "compiled_vs_numpy_max_state_diff": numpy_gap,
           "drake_wall_s_per_rollout_median": med(t_drake), "drake_sim_s_per_wall_s": rate_drake,
           "drake_controller_share": float(np.sum(t_ctrl) / np.sum(t_drake)),
           "ours_over_drake": rate_ours / rate_drake,
           "impacts_ours": np.bincount(roll.impacts).tolist(), "fallen_ours": int(roll.fallen.sum()),
           "impacts_drake": [int(d[2]) for d in dk], "same_impact_count": same_impacts,
           "max_state_gap_after": gap, "load": load()}
    print(f"hybrid rollouts, compass gait under its gait TVLQR, {duration:.3f} s ({steps} strikes), dt {dt} "
          f"({fig['load']}):")
    print(f"  ours  {batch} states batched: {rate_ours:.0f} simulated s per wall s "
          f"(median of {reps} runs, {med(t_ours):.2f} s each); impacts per rollout {fig['impacts_ours']} "
          f"(count by number), {fig['fallen_ours']} fell; numba kernels {'on' if available() else 'MISSING'}")
    print(f"  ours with the numpy RK4 instead (before lqrtree.kernels): {rate_numpy:.0f} simulated s per wall s; "
          f"compiled / numpy {fig['compiled_over_numpy']:.2f} x, states differ by at most {numpy_gap:.1e}")
    print(f"  Drake Simulator, {drake_states} states one by one: {rate_drake:.1f} simulated s per wall s "
          f"({fig['drake_controller_share']:.0%} of it inside our controller's calls)")
    print(f"  ratio ours / Drake: {fig['ours_over_drake']:.0f} x; the same impact count in {same_impacts} of "
          f"{drake_states}; state after {steps} strikes, max |ours - Drake|: {max(gap):.1e} "
          f"(median {np.median(gap):.1e})")
    return fig


# ---- policy call -----------------------------------------------------------------------------
def bench_policy(nodes: int = 500) -> dict:
    from control_call import measure
    res = measure("pendulum", nodes)
    res["load"] = load()
    print(f"policy call, {res['nodes']}-node pendulum tree ({res['rows']} rows), {res['calls']} calls "
          f"({res['load']}): median {res['median_us']:.1f} us, p90 {res['p90_us']:.1f} us; "
          f"full look-up (first call) median {res['first_call_lookup_median_us'] / 1e3:.2f} ms")
    return res


# ---- tree builds -----------------------------------------------------------------------------
def bench_trees() -> dict:
    import json
    out = {}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # the cart-pole also with its numpy RK4 (LQRTREE_NUMBA=0), right after: the kernels' share
    for system, numba in (("pendulum", "1"), ("cart-pole", "1"), ("cart-pole", "0")):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "lqrtree", "build", system, "--out", d, "--quiet"],
                           check=True, env=dict(env, LQRTREE_NUMBA=numba), cwd=root, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            with open(os.path.join(d, "report.json")) as fh:
                rep = json.load(fh)
        key = system if numba == "1" else system + "_numpy_rk4"
        out[key] = {"wall_s": wall, "load": load(), "report": rep}
        tb = {k: round(v, 1) for k, v in rep.get("time_breakdown_s", {}).items()}
        print(f"tree build, `lqrtree build {system}` (defaults{', LQRTREE_NUMBA=0' if numba == '0' else ''}), "
              f"wall {wall:.1f} s ({out[key]['load']}): {rep.get('nodes', '?')} nodes, "
              f"{rep.get('samples', '?')} samples, time {tb}")
    return out


SECTIONS = {"colloc": bench_collocation, "tvlqr": bench_tvlqr, "hybrid": bench_hybrid,
            "policy": bench_policy, "trees": bench_trees}

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=",".join(SECTIONS), help="comma-separated: " + ", ".join(SECTIONS))
    a = ap.parse_args()
    print(f"commit {git_rev()}, thread pools pinned to 1, {load()}")
    results = {"commit": git_rev(), "machine": machine()}
    for name in a.only.split(","):
        results[name] = SECTIONS[name]()
    results["load_end"] = load()
    print("wrote", write_json("components.json", results))
