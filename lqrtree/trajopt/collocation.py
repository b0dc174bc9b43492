"""Direct collocation (Hermite-Simpson) point to point, through impacts, and periodic.

One transcription serves every case: a trajectory is a sequence of segments (modes) joined by
impacts (guard(x) = 0 and x+ = reset(x-)); a periodic orbit adds x_start = reset(x_end).  The
defects of all segments are one vectorised constraint with an exact Jacobian assembled from the
system's analytic A, B (floats, packed into AutoDiff once) on a declared sparsity pattern, so the
solver (SNOPT, IPOPT as fall-back) sees true gradients and the Jacobian's true structure, and
Python runs once per evaluation, not once per knot; the cost is a symbolic expression that Drake
evaluates itself.
"""
from __future__ import annotations

import gc
import time

import numpy as np
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

from .. import kernels
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from ..trajectory import Segment, Trajectory
from .defects import Layout, autodiff_constraint, defect_pattern, model_derivatives, segment_defects
from .options import CollocationOptions, CollocationResult, Timeout


def collocate(sys: System, x_start: np.ndarray | None, x_end: np.ndarray | None, *,
              impacts: int = 0, periodic: bool = False, options: CollocationOptions | None = None,
              rng: np.random.Generator | None = None,
              guess: Trajectory | None = None,
              extra_constraints=None, stop: StopCondition = NEVER) -> CollocationResult:
    """Plan from ``x_start`` to ``x_end`` through ``impacts`` impacts (mode sequence of
    ``impacts + 1`` segments), or a periodic orbit (``periodic=True``: x_start = reset(x_end)).

    ``x_start``/``x_end`` may be None (free).  Failures (infeasible, timed out, solver error) come
    back as ``success=False``, never as exceptions.  ``stop`` ends a solve early once it
    holds (a build's :class:`lqrtree.stopping.StopCondition`: out of time or interrupted).
    """
    # no cyclic garbage collection meanwhile: the program's construction and every evaluation
    # allocate objects by the thousand (AutoDiff scalars, symbolic terms; freed by their reference
    # counts), which set off collections of the whole heap: ~12 % of a 21-knot solve
    was = gc.isenabled()
    gc.disable()
    try:
        return _collocate(sys, x_start, x_end, impacts, periodic, options, rng, guess,
                          extra_constraints, stop)
    finally:
        if was:
            gc.enable()


def _collocate(sys, x_start, x_end, impacts, periodic, options, rng, guess, extra_constraints,
               stop) -> CollocationResult:
    opt = options or CollocationOptions()
    rng = rng or np.random.default_rng(0)
    n, m = sys.n, sys.m
    nseg = impacts + 1
    lay = Layout(n, m, [opt.knots] * nseg)
    prog = MathematicalProgram()
    size = lay.size
    z = prog.NewContinuousVariables(size, "z")
    t_start = time.perf_counter()

    def check_time():
        # raised inside the solver's callback: the solve ends, the result is a failure
        if time.perf_counter() - t_start > opt.timeout_s or stop():
            raise Timeout()

    def ended():
        return "stopped" if stop() else f"timed out after {opt.timeout_s:g} s"

    # ---- dynamics defects of all segments (one constraint, exact sparse Jacobian) ----------
    # SNOPT is told the Jacobian's pattern (each interval's n rows depend on its two knots and
    # the segment's duration): without it SNOPT factorised the dense (N-1)n x size matrix.  The
    # defects are per unit time (as DirectCollocation's): divided by h, from the paper's guess
    # the swing-up succeeded for 10 of 10 seeds at 21 and 41 knots, against 7 and 8 of 10
    # (benchmarks/components.py), and the feasibility tolerance holds the states tighter.
    rows, cols = defect_pattern(lay)
    n_def = sum((N - 1) * n for N in lay.knots)

    flat = rows * size + cols
    jac = np.zeros((n_def, size))          # entries off the pattern stay zero: one buffer
    fj = model_derivatives(sys)            # f, A, B of a batch of knots (also the strikes' rate)

    def defects(zv):
        check_time()
        parts = [segment_defects(sys, X, U, T, fj) for X, U, T in lay.unpack(zv)]
        if len(parts) == 1:
            jac.flat[flat] = parts[0][1].ravel()
            return parts[0][0].ravel(), jac
        jac.flat[flat] = np.concatenate([p[1].ravel() for p in parts])
        return np.concatenate([p[0].ravel() for p in parts]), jac

    solve = {"identity": False}        # (autodiff_constraint: checked once per Solve)
    b = prog.AddConstraint(autodiff_constraint(defects, solve), np.zeros(n_def), np.zeros(n_def), z)
    b.evaluator().SetGradientSparsityPattern(list(zip(rows.tolist(), cols.tolist())))

    # ---- impacts: guard(x-) = 0 and x+ = reset(x-) -------------------------------------------
    rj = kernels.reset_kernel(sys)          # the reset and its Jacobian compiled (None: numpy)
    if rj is None:
        def rj(x):
            return sys.reset(x), sys.reset_jacobian(x)

    def impact_constraint(src_idx, dst_idx):
        def fun(zv):
            xm, xp = zv[: n], zv[n:]
            g = sys.guard(xm)
            r, Jr = rj(xm)
            val = np.concatenate([[g], xp - r])
            jac = np.zeros((n + 1, 2 * n))
            jac[0, :n] = sys.guard_gradient(xm)
            jac[1:, :n] = -Jr
            jac[1:, n:] = np.eye(n)
            return val, jac
        vars_ = np.concatenate([z[src_idx], z[dst_idx]])
        prog.AddConstraint(autodiff_constraint(fun), np.zeros(n + 1), np.zeros(n + 1), vars_)

    def strike_direction(src_idx, u_idx):
        # d guard / dt = grad g . f(x-, u-) <= -strike_rate_min (the guard's curvature term is
        # left out of the Jacobian: zero for guards linear in the state, as the walker's)
        def fun(zv):
            xm, um = zv[:n], zv[n:]
            gg = sys.guard_gradient(xm)
            F, A, B = fj(xm[None], um[None])
            return np.array([gg @ F[0]]), np.concatenate([gg @ A[0], gg @ B[0]])[None]
        prog.AddConstraint(autodiff_constraint(fun), np.array([-np.inf]), np.array([-opt.strike_rate_min]),
                           np.concatenate([z[src_idx], z[u_idx]]))

    def strike_side(src_idx):
        a = sys.guard_active_normal
        if a is not None:
            prog.AddLinearConstraint(np.asarray(a, float)[None], [opt.strike_clearance], [np.inf], z[src_idx])

    for s in range(impacts):
        impact_constraint(lay.x_idx[s][-1], lay.x_idx[s + 1][0])
        strike_direction(lay.x_idx[s][-1], lay.u_idx[s][-1])
        strike_side(lay.x_idx[s][-1])
    if periodic:
        impact_constraint(lay.x_idx[-1][-1], lay.x_idx[0][0])
        strike_direction(lay.x_idx[-1][-1], lay.u_idx[-1][-1])
        # (no strike_side here: a gait's step ends with its legs apart anyway, and the extra
        # inactive row moves SNOPT's stopping point by ~3e-3 in the gait)

    # ---- boundary conditions, input and duration limits --------------------------------------
    if x_start is not None:
        prog.AddBoundingBoxConstraint(x_start, x_start, z[lay.x_idx[0][0]])
    if x_end is not None:
        prog.AddBoundingBoxConstraint(x_end, x_end, z[lay.x_idx[-1][-1]])
    for s in range(nseg):
        U_vars = z[lay.u_idx[s]].ravel()
        N = lay.knots[s]
        if opt.state_bounds is not None:
            lo, hi = (np.asarray(b, float) for b in opt.state_bounds)
            prog.AddBoundingBoxConstraint(np.tile(lo, N), np.tile(hi, N), z[lay.x_idx[s]].ravel())
        prog.AddBoundingBoxConstraint(np.tile(sys.u_min, N), np.tile(sys.u_max, N), U_vars)
        prog.AddBoundingBoxConstraint(opt.duration_bounds[0], opt.duration_bounds[1], z[lay.T_idx[s]])
    if extra_constraints is not None:
        extra_constraints(prog, z, lay)

    # ---- cost: integral u'Ru dt (trapezoid) + time weight * duration ---------------------------
    # a symbolic expression of the inputs and durations, which Drake evaluates and differentiates
    # itself (a Python cost cost ~70 us of AutoDiff packing per evaluation)
    R = np.asarray(sys.R, dtype=float)
    total = 0.0
    for ui, ti, N in zip(lay.u_idx, lay.T_idx, lay.knots):
        U, T = z[ui], z[ti]
        w = np.full(N, 1.0); w[0] = w[-1] = 0.5
        q = sum(w[k] * R[i, j] * U[k, i] * U[k, j]
                for k in range(N) for i in range(m) for j in range(m) if R[i, j] != 0.0)
        total = total + T * (q / (N - 1)) + opt.time_weight * T
    prog.AddCost(total)

    # ---- initial guess: straight line in state, random inputs (the paper's) ------------------
    guess_seed = int(rng.integers(2**32))

    def initial_guess(variant: int) -> np.ndarray:
        vrng = np.random.default_rng([guess_seed, variant])
        z0 = np.zeros(size)
        if guess is not None and variant == 0:
            for s, seg in enumerate(guess.segments[:nseg]):
                tq = np.linspace(seg.t0, seg.tf, lay.knots[s])
                xg, ug = seg(tq)
                z0[lay.x_idx[s]] = xg
                z0[lay.u_idx[s]] = ug
                z0[lay.T_idx[s]] = np.clip(seg.tf - seg.t0, *opt.duration_bounds)
            return z0
        xa = x_start if x_start is not None else (x_end if x_end is not None else np.zeros(n))
        xb = x_end if x_end is not None else xa
        total = sum(lay.knots)
        line = xa + np.linspace(0.0, 1.0, total)[:, None] * (xb - xa)
        lo, hi = opt.duration_bounds
        # the retry starts from a longer duration: slow, gentle motions are feasible more often
        T_guess = 0.5 * (lo + hi) if variant == 0 else lo + 0.8 * (hi - lo)
        mid, half = 0.5 * (sys.u_max + sys.u_min), 0.5 * (sys.u_max - sys.u_min)
        # the retry's inputs are the middle of their range, no noise: from rest the pendulum's
        # swing-up failed from 3 of 10 random-input guesses (SNOPT: locally infeasible), and from
        # none of 10 zero-input ones (benchmarks/components.py)
        scale = opt.guess_input_scale if variant == 0 else 0.0
        k = 0
        for s in range(nseg):
            N = lay.knots[s]
            z0[lay.x_idx[s]] = line[k:k + N]; k += N
            z0[lay.u_idx[s]] = mid + scale * half * vrng.uniform(-1, 1, size=(N, m))
            z0[lay.T_idx[s]] = T_guess
        return z0

    # the first solver, with ``retries`` more tries from other guesses after a failure; then the
    # other solver once (``fallback``), which also covers a solver that is missing or broke
    other = {"snopt": "ipopt", "ipopt": "snopt"}[opt.solver]
    attempts = [(opt.solver, v) for v in range(1 + opt.retries)] + ([(other, 0)] if opt.fallback else [])
    last_status = ""
    used = opt.solver
    i = 0
    while i < len(attempts):
        name, variant = attempts[i]
        i += 1
        used = name
        solver = SnoptSolver() if name == "snopt" else IpoptSolver()
        if not solver.available():
            last_status = f"{name}: not available"
            continue
        so = SolverOptions()
        remaining = opt.timeout_s - (time.perf_counter() - t_start)
        if remaining <= 0:
            last_status = f"{name}: timed out after {opt.timeout_s:g} s"
            break
        if name == "snopt":
            so.SetOption(solver.solver_id(), "Major iterations limit", opt.major_iterations)
            so.SetOption(solver.solver_id(), "Major feasibility tolerance", opt.tolerance)
            so.SetOption(solver.solver_id(), "Major optimality tolerance", opt.optimality_tolerance)
            so.SetOption(solver.solver_id(), "Hessian updates", opt.hessian_updates)
            # no finite-difference check of the derivatives at the first point (one evaluation
            # of ~60 at 21 knots): they are exact, and tests/trajopt/test_trajopt.py checks them
            so.SetOption(solver.solver_id(), "Verify level", -1)
        else:
            so.SetOption(solver.solver_id(), "max_iter", opt.ipopt_iterations)
            so.SetOption(solver.solver_id(), "max_wall_time", float(remaining))
            so.SetOption(solver.solver_id(), "tol", opt.tolerance)
            so.SetOption(solver.solver_id(), "print_level", 0)
        solve["identity"] = False
        try:
            res = solver.Solve(prog, initial_guess(variant), so)
        except Timeout:
            last_status = f"{name}: {ended()}"
            break
        except Exception as exc:  # the solver's own failure is a planning failure, not a crash
            if isinstance(exc.__cause__, Timeout) or "Timeout" in repr(exc):
                last_status = f"{name}: {ended()}"
                break
            last_status = f"{name}: {type(exc).__name__}: {exc}"
            continue
        last_status = f"{name}: {res.get_solution_result()}"
        if name == "snopt":
            last_status += f" info {res.get_solver_details().info}"
        if not res.is_success():
            continue
        zs = res.GetSolution(z)
        traj = _to_trajectory(sys, lay, zs)
        info = {"attempt": i}
        return CollocationResult(True, traj, float(res.get_optimal_cost()), name, last_status,
                                 time.perf_counter() - t_start, info)
    return CollocationResult(False, None, solver=used, status=last_status,
                             wall_time_s=time.perf_counter() - t_start)


def _to_trajectory(sys: System, lay: Layout, zs: np.ndarray) -> Trajectory:
    segs, t0 = [], 0.0
    for X, U, T in lay.unpack(zs):
        t = t0 + np.linspace(0.0, T, X.shape[0])
        segs.append(Segment(t, X.copy(), U.copy(), sys.f(X, U)))
        t0 = t[-1]
    return Trajectory(segs)
