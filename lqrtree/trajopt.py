"""Direct collocation (Hermite-Simpson) point to point, through impacts, and periodic.

One transcription serves every case: a trajectory is a sequence of segments (modes) joined by
impacts (guard(x) = 0 and x+ = reset(x-)); a periodic orbit adds x_start = reset(x_end).  The
defects of all segments are one vectorised constraint with an exact Jacobian assembled from the
system's analytic A, B, so the solver (SNOPT, IPOPT as fall-back) sees true gradients and Python
runs once per evaluation, not once per knot.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

from .systems.base import System
from .trajectory import Segment, Trajectory


class _Timeout(RuntimeError):
    pass


@dataclass
class CollocationOptions:
    """Settings of one collocation solve (documented defaults)."""

    knots: int = 21                    #: knots per segment
    duration_bounds: tuple[float, float] = (0.2, 4.0)  #: bounds of each segment's duration [s]
    time_weight: float = 1.0           #: cost = integral u'Ru dt + time_weight * duration
    timeout_s: float = 40.0            #: wall-clock limit of one solve (the paper's 40 s)
    solver: str = "snopt"              #: "snopt" or "ipopt"
    #: after the first solver's tries fail (or it is missing, or raised), try the other once
    fallback: bool = True
    #: further tries from another initial guess after a local infeasibility
    retries: int = 1
    major_iterations: int = 300
    tolerance: float = 1e-6
    #: random initial inputs are drawn in this fraction of the input range (1: the paper's guess;
    #: for strong actuators full-range noise makes the first iterate so infeasible that the
    #: solver gives up, so such systems document a smaller scale)
    guess_input_scale: float = 1.0
    #: optional (low, high) bounds on every knot's state (e.g. keep a walker's legs below horizontal)
    state_bounds: tuple | None = None
    #: after a failed connection, the planner tries the same start once more per wrapped angle
    #: and direction with that angle shifted by +-2 pi (the same physical state, planned the other
    #: way round the circle: a straight-line guess through the other side)
    alternative_windings: bool = False
    #: replace the solution by the closed-loop rollout of the true dynamics under its TVLQR before
    #: the funnel is verified (the interpolant's defects between knots, which the verifier sees as
    #: a drift of the nominal, are gone); the planner shrinks the end level by the end-point miss
    closed_loop_nominal: bool = False
    #: an impact must be approached from the guard's positive side, the guard falling at least this
    #: fast there [guard units / s]: the hybrid simulator (and a real foot) strikes only on a
    #: downward crossing; without it 5 of 90 pre-impact pieces of a 96-node walker tree planned
    #: their strike where the swing foot rose out of the ground, and states in their funnels
    #: struck ~50 ms late and fell.  (The gait strikes at about -4.6; those pieces at +0.2..+1.5.)
    strike_rate_min: float = 0.1
    #: at every planned strike the state is this far inside the guard's active side
    #: (``System.guard_active_normal``: a walker's swing leg in front, by this many rad); without
    #: it a quarter of the trajectories collocated into the walker's gait "struck" with the swing
    #: leg behind, which the simulator (and Drake) never do, and their rollouts fell
    strike_clearance: float = 0.05


@dataclass
class PhaseEnd:
    """An end anywhere on a curve: x_N = x*(tau) with the phase tau a decision variable in
    [lo, hi] (a branch may end at any phase of a gait instead of at one point of it).

    ``curve(tau)`` returns (x*(tau), dx*/dtau); the constraint's Jacobian is [I, -dx*/dtau]."""

    curve: object
    lo: float
    hi: float
    guess: float


@dataclass
class CollocationResult:
    success: bool
    trajectory: Trajectory | None
    cost: float = float("nan")
    solver: str = ""
    status: str = ""
    wall_time_s: float = 0.0
    info: dict = field(default_factory=dict)


class _Layout:
    """Index book-keeping of the decision vector z = [X_0, U_0, T_0, X_1, U_1, T_1, ...]."""

    def __init__(self, n: int, m: int, knots: list[int]):
        self.n, self.m, self.knots = n, m, knots
        self.x_idx, self.u_idx, self.T_idx = [], [], []
        off = 0
        for N in knots:
            self.x_idx.append(off + np.arange(N * n).reshape(N, n)); off += N * n
            self.u_idx.append(off + np.arange(N * m).reshape(N, m)); off += N * m
            self.T_idx.append(off); off += 1
        self.size = off

    def unpack(self, z: np.ndarray):
        return [(z[xi], z[ui], z[ti]) for xi, ui, ti in zip(self.x_idx, self.u_idx, self.T_idx)]


def autodiff_constraint(fun):
    """Wrap ``fun(z) -> (value, jacobian)`` for MathematicalProgram (floats or AutoDiffXd)."""

    def wrapped(z):
        if z.dtype == object:
            zv = ExtractValue(z).ravel()
            val, jac = fun(zv)
            return InitializeAutoDiff(val, jac @ ExtractGradient(z)).ravel()
        return fun(z)[0]

    return wrapped


def _segment_defects(sys: System, X, U, T):
    """Hermite-Simpson defects of one segment and their Jacobian blocks."""
    N, n = X.shape
    m = U.shape[1]
    h = T / (N - 1)
    F = sys.f(X, U)
    A, B = sys.jacobians(X, U)
    xc = 0.5 * (X[:-1] + X[1:]) + h / 8 * (F[:-1] - F[1:])
    uc = 0.5 * (U[:-1] + U[1:])
    Fc = sys.f(xc, uc)
    Ac, Bc = sys.jacobians(xc, uc)
    d = X[:-1] - X[1:] + h / 6 * (F[:-1] + 4 * Fc + F[1:])
    I = np.eye(n)
    dxc_dx0 = 0.5 * I + h / 8 * A[:-1]
    dxc_dx1 = 0.5 * I - h / 8 * A[1:]
    dfc_dx0 = Ac @ dxc_dx0
    dfc_dx1 = Ac @ dxc_dx1
    dfc_du0 = Ac @ (h / 8 * B[:-1]) + 0.5 * Bc
    dfc_du1 = Ac @ (-h / 8 * B[1:]) + 0.5 * Bc
    J = {
        "x0": I + h / 6 * (A[:-1] + 4 * dfc_dx0),
        "x1": -I + h / 6 * (4 * dfc_dx1 + A[1:]),
        "u0": h / 6 * (B[:-1] + 4 * dfc_du0),
        "u1": h / 6 * (4 * dfc_du1 + B[1:]),
    }
    dd_dh = (F[:-1] + 4 * Fc + F[1:]) / 6 + h / 6 * 4 * np.einsum("kij,kj->ki", Ac, (F[:-1] - F[1:]) / 8)
    J["T"] = dd_dh / (N - 1)
    return d, J, F


def collocate(sys: System, x_start: np.ndarray | None, x_end: np.ndarray | None, *,
              impacts: int = 0, periodic: bool = False, options: CollocationOptions | None = None,
              rng: np.random.Generator | None = None,
              guess: Trajectory | None = None,
              extra_constraints=None, abort=None, end_phase: PhaseEnd | None = None) -> CollocationResult:
    """Plan from ``x_start`` to ``x_end`` through ``impacts`` impacts (mode sequence of
    ``impacts + 1`` segments), or a periodic orbit (``periodic=True``: x_start = reset(x_end)).

    ``x_start``/``x_end`` may be None (free); ``end_phase`` puts the end on a curve at a free
    phase instead (``info["end_phase"]`` is the phase found).  Failures (infeasible, timed out, solver error) come
    back as ``success=False``, never as exceptions.  ``abort()`` returning True ends a solve early
    (a build's :class:`lqrtree.stopping.StopCondition`: out of time or interrupted).
    """
    opt = options or CollocationOptions()
    rng = rng or np.random.default_rng(0)
    n, m = sys.n, sys.m
    nseg = impacts + 1
    lay = _Layout(n, m, [opt.knots] * nseg)
    prog = MathematicalProgram()
    size = lay.size + (end_phase is not None)          # the free end phase is the last variable
    z = prog.NewContinuousVariables(size, "z")
    t_start = time.perf_counter()

    def check_time():
        # raised inside the solver's callback: the solve ends, the result is a failure
        if time.perf_counter() - t_start > opt.timeout_s or (abort is not None and abort()):
            raise _Timeout()

    def ended():
        return "stopped" if abort is not None and abort() else f"timed out after {opt.timeout_s:g} s"

    # ---- dynamics defects of all segments (one constraint, exact Jacobian) -------------------
    rows_per_seg = [(N - 1) * n for N in lay.knots]
    n_def = sum(rows_per_seg)

    def defects(zv):
        check_time()
        val = np.empty(n_def)
        jac = np.zeros((n_def, size))
        r = 0
        for s, (X, U, T) in enumerate(lay.unpack(zv)):
            d, J, _ = _segment_defects(sys, X, U, T)
            N = X.shape[0]
            rows = r + np.arange((N - 1) * n).reshape(N - 1, n)
            val[rows] = d
            xi, ui = lay.x_idx[s], lay.u_idx[s]
            ri = rows[:, :, None]
            jac[ri, xi[:-1][:, None, :]] = J["x0"]
            jac[ri, xi[1:][:, None, :]] = J["x1"]
            jac[ri, ui[:-1][:, None, :]] = J["u0"]
            jac[ri, ui[1:][:, None, :]] = J["u1"]
            jac[rows, lay.T_idx[s]] = J["T"]
            r += (N - 1) * n
        return val, jac

    prog.AddConstraint(autodiff_constraint(defects), np.zeros(n_def), np.zeros(n_def), z)

    # ---- impacts: guard(x-) = 0 and x+ = reset(x-) -------------------------------------------
    def impact_constraint(src_idx, dst_idx):
        def fun(zv):
            xm, xp = zv[: n], zv[n:]
            g = sys.guard(xm)
            val = np.concatenate([[g], xp - sys.reset(xm)])
            jac = np.zeros((n + 1, 2 * n))
            jac[0, :n] = sys.guard_gradient(xm)
            jac[1:, :n] = -sys.reset_jacobian(xm)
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
            A, B = sys.jacobians(xm, um)
            return np.array([gg @ sys.f(xm, um)]), np.concatenate([gg @ A, gg @ B])[None]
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
    if end_phase is not None:
        def on_curve(zv):
            xc, dxc = end_phase.curve(float(zv[n]))
            return zv[:n] - xc, np.hstack([np.eye(n), -np.asarray(dxc, float)[:, None]])
        prog.AddConstraint(autodiff_constraint(on_curve), np.zeros(n), np.zeros(n),
                           np.concatenate([z[lay.x_idx[-1][-1]], z[-1:]]))
        prog.AddBoundingBoxConstraint(end_phase.lo, end_phase.hi, z[-1])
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
    R = np.asarray(sys.R, dtype=float)

    def cost(zv):
        val = 0.0
        grad = np.zeros(size)
        for s, (X, U, T) in enumerate(lay.unpack(zv)):
            N = X.shape[0]
            w = np.full(N, 1.0); w[0] = w[-1] = 0.5
            h = T / (N - 1)
            q = np.einsum("ki,ij,kj->k", U, R, U)
            val += h * np.dot(w, q) + opt.time_weight * T
            grad[lay.u_idx[s]] = h * w[:, None] * 2 * (U @ R)
            grad[lay.T_idx[s]] = np.dot(w, q) / (N - 1) + opt.time_weight
        return np.array([val]), grad[None, :]

    prog.AddCost(lambda zz: autodiff_constraint(cost)(zz)[0], z)

    # ---- initial guess: straight line in state, random inputs (the paper's) ------------------
    guess_seed = int(rng.integers(2**32))

    def initial_guess(variant: int) -> np.ndarray:
        vrng = np.random.default_rng([guess_seed, variant])
        z0 = np.zeros(size)
        if end_phase is not None:
            z0[-1] = end_phase.guess
        if guess is not None and variant == 0:
            for s, seg in enumerate(guess.segments[:nseg]):
                tq = np.linspace(seg.t0, seg.tf, lay.knots[s])
                xg, ug = seg(tq)
                z0[lay.x_idx[s]] = xg
                z0[lay.u_idx[s]] = ug
                z0[lay.T_idx[s]] = np.clip(seg.tf - seg.t0, *opt.duration_bounds)
            return z0
        xa = x_start if x_start is not None else (x_end if x_end is not None else np.zeros(n))
        xb = x_end if x_end is not None else (
            end_phase.curve(end_phase.guess)[0] if end_phase is not None else xa)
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
            so.SetOption(solver.solver_id(), "Major optimality tolerance", 1e-4)
        else:
            so.SetOption(solver.solver_id(), "max_iter", 10 * opt.major_iterations)
            so.SetOption(solver.solver_id(), "max_wall_time", float(remaining))
            so.SetOption(solver.solver_id(), "tol", opt.tolerance)
            so.SetOption(solver.solver_id(), "print_level", 0)
        try:
            res = solver.Solve(prog, initial_guess(variant), so)
        except _Timeout:
            last_status = f"{name}: {ended()}"
            break
        except Exception as exc:  # the solver's own failure is a planning failure, not a crash
            if isinstance(exc.__cause__, _Timeout) or "_Timeout" in repr(exc):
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
        if end_phase is not None:
            info["end_phase"] = float(zs[-1])
        return CollocationResult(True, traj, float(res.get_optimal_cost()), name, last_status,
                                 time.perf_counter() - t_start, info)
    return CollocationResult(False, None, solver=used, status=last_status,
                             wall_time_s=time.perf_counter() - t_start)


def _to_trajectory(sys: System, lay: _Layout, zs: np.ndarray) -> Trajectory:
    segs, t0 = [], 0.0
    for X, U, T in lay.unpack(zs):
        t = t0 + np.linspace(0.0, T, X.shape[0])
        segs.append(Segment(t, X.copy(), U.copy(), sys.f(X, U)))
        t0 = t[-1]
    return Trajectory(segs)
