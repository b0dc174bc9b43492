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
from dataclasses import dataclass, field

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

from . import kernels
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
    #: IPOPT's iteration limit (its successes in pendulum trees took under 100; its failures ran
    #: up to the limit, 3000 before, 8 s each)
    ipopt_iterations: int = 200
    #: further tries from another initial guess after a local infeasibility
    retries: int = 1
    major_iterations: int = 300
    #: SNOPT's "Hessian updates": above 75 variables SNOPT keeps a limited-memory Hessian of 10
    #: updates by default; with 40 the 41-knot swing-up took 102 evaluations instead of 293
    #: (benchmarks/components.py); for smaller problems (full-memory Hessian) it resets it
    hessian_updates: int = 40
    tolerance: float = 1e-6
    #: SNOPT's major optimality tolerance (relative)
    optimality_tolerance: float = 1e-4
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
        """Each segment's (X, U, T): views of z (each block is contiguous)."""
        out = []
        for xi, ui, ti, N in zip(self.x_idx, self.u_idx, self.T_idx, self.knots):
            x0, u0 = xi[0, 0], ui[0, 0]
            out.append((z[x0:x0 + N * self.n].reshape(N, self.n), z[u0:u0 + N * self.m].reshape(N, self.m), z[ti]))
        return out


def autodiff_constraint(fun, solve: dict | None = None):
    """Wrap ``fun(z) -> (value, jacobian)`` for MathematicalProgram (floats or AutoDiffXd).

    ``solve``: a dict whose "identity" the caller sets False before each Solve; the first AutoDiff
    call of a solve that brings the identity gradient sets it, and the rest of that solve skip
    the check (a Drake solver builds every call's input gradient alike: the identity, times the
    variable scaling, which does not change within a solve)."""

    def wrapped(z):
        if z.dtype == object:
            val, jac = fun(ExtractValue(z).ravel())
            if solve is None or not solve["identity"]:
                dz = ExtractGradient(z)
                # the solvers hand the binding's variables in with an identity gradient: skip
                # the product then (at 41 knots it was a 80 x 124 x 124 matmul per evaluation)
                if dz.shape != (len(z), len(z)) or not _is_identity(dz):
                    jac = jac @ dz
                elif solve is not None:
                    solve["identity"] = True
            return InitializeAutoDiff(val, jac).ravel()
        return fun(z)[0]

    return wrapped


def _is_identity(a: np.ndarray) -> bool:
    return bool(np.all(a.ravel()[::len(a) + 1] == 1.0)) and np.count_nonzero(a) == len(a)


def model_derivatives(sys: System):
    """``fj(X, U) -> (f, A, B)`` of a batch of knots: compiled where the kernels have the model
    (lqrtree.kernels.jacobians_kernel), else the system's own f and jacobians."""
    fj = kernels.jacobians_kernel(sys)
    if fj is None:
        def fj(X, U):
            return (sys.f(X, U),) + tuple(sys.jacobians(X, U))
    return fj


def _segment_defects(sys: System, X, U, T, fj=None):
    """Hermite-Simpson defects of one segment per unit time, (N-1, n), and their Jacobian blocks
    (N-1, n, 2n + 2m + 1): columns x_k, x_k+1, u_k, u_k+1, T (the order of ``_defect_pattern``).

    With h = T / (N-1), the midpoint x_c = (x_k + x_k+1)/2 + h/8 (f_k - f_k+1) and
    d = (x_k - x_k+1) / h + (f_k + 4 f_c + f_k+1) / 6:  d d/dx_k = I/h + A_k/6 + A_c/3 + h/12 A_c A_k,
    d d/du_k = B_k/6 + B_c/3 + h/12 A_c B_k; for k+1 the signs of I/h and of the h/12 terms flip;
    d d/dT = A_c (f_k - f_k+1) / (12 (N-1)) - (x_k - x_k+1) / (h T).  The arithmetic around the
    system's f and jacobians is compiled (lqrtree.kernels) where numba is available."""
    if not kernels.available():
        return _segment_defects_numpy(sys, X, U, T)
    N, n = X.shape
    m = U.shape[1]
    h = T / (N - 1)
    fj = fj or model_derivatives(sys)
    F, A, B = fj(X, U)
    xc, uc = kernels.hermite_simpson_midpoints(X, U, F, h)
    Fc, Ac, Bc = fj(xc, uc)
    d, J = np.empty((N - 1, n)), np.empty((N - 1, n, 2 * n + 2 * m + 1))
    kernels.hermite_simpson_defects(X, F, A, B, Fc, Ac, Bc, h, T, d, J)
    return d, J


def _segment_defects_numpy(sys: System, X, U, T):
    """``_segment_defects`` in numpy (where numba is missing)."""
    N, n = X.shape
    m = U.shape[1]
    h = T / (N - 1)
    F = sys.f(X, U)
    A, B = sys.jacobians(X, U)
    dF = F[:-1] - F[1:]
    xc = 0.5 * (X[:-1] + X[1:]) + (h / 8) * dF
    uc = 0.5 * (U[:-1] + U[1:])
    Fc = sys.f(xc, uc)
    Ac, Bc = sys.jacobians(xc, uc)
    dX = X[:-1] - X[1:]
    d = dX / h + (F[:-1] + F[1:] + 4.0 * Fc) / 6
    D = np.concatenate([A[:-1], A[1:], B[:-1], B[1:]], axis=2)       # (N-1, n, 2n + 2m)
    sign, eye = _block_constants(n, m)
    J = np.empty((N - 1, n, 2 * n + 2 * m + 1))
    Jd = J[..., :-1]
    np.matmul(Ac, D, out=Jd)
    Jd *= (h / 12) * sign
    Jd += D / 6 + eye / h
    Jd[..., :n] += Ac / 3
    Jd[..., n:2 * n] += Ac / 3
    Jd[..., 2 * n:2 * n + m] += Bc / 3
    Jd[..., 2 * n + m:] += Bc / 3
    J[..., -1] = np.matmul(Ac, dF[..., None])[..., 0] / (12 * (N - 1)) - dX / (h * T)
    return d, J


_BLOCKS: dict = {}


def _block_constants(n: int, m: int):
    """The sign of the h/12 terms per column block (+ for knot k, - for k+1) and [I, -I, 0, 0]."""
    if (n, m) not in _BLOCKS:
        sign = np.concatenate([np.ones(n), -np.ones(n), np.ones(m), -np.ones(m)])
        eye = np.hstack([np.eye(n), -np.eye(n), np.zeros((n, 2 * m))])
        _BLOCKS[n, m] = (sign, eye)
    return _BLOCKS[n, m]


def _defect_pattern(lay: _Layout):
    """Rows and columns of the defects' Jacobian entries, in the order of the blocks of
    ``_segment_defects`` segment after segment."""
    n = lay.n
    rows, cols, r = [], [], 0
    for xi, ui, ti, N in zip(lay.x_idx, lay.u_idx, lay.T_idx, lay.knots):
        c = np.concatenate([xi[:-1], xi[1:], ui[:-1], ui[1:], np.full((N - 1, 1), ti)], axis=1)  # (N-1, w)
        rr = r + np.arange((N - 1) * n).reshape(N - 1, n)
        rows.append(np.broadcast_to(rr[:, :, None], (N - 1, n, c.shape[1])).ravel())
        cols.append(np.broadcast_to(c[:, None, :], (N - 1, n, c.shape[1])).ravel())
        r += (N - 1) * n
    return np.concatenate(rows), np.concatenate(cols)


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
    # no cyclic garbage collection meanwhile: the program's construction and every evaluation
    # allocate objects by the thousand (AutoDiff scalars, symbolic terms; freed by their reference
    # counts), which set off collections of the whole heap: ~12 % of a 21-knot solve
    was = gc.isenabled()
    gc.disable()
    try:
        return _collocate(sys, x_start, x_end, impacts, periodic, options, rng, guess,
                          extra_constraints, abort, end_phase)
    finally:
        if was:
            gc.enable()


def _collocate(sys, x_start, x_end, impacts, periodic, options, rng, guess, extra_constraints,
               abort, end_phase) -> CollocationResult:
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

    # ---- dynamics defects of all segments (one constraint, exact sparse Jacobian) ----------
    # SNOPT is told the Jacobian's pattern (each interval's n rows depend on its two knots and
    # the segment's duration): without it SNOPT factorised the dense (N-1)n x size matrix.  The
    # defects are per unit time (as DirectCollocation's): divided by h, from the paper's guess
    # the swing-up succeeded for 10 of 10 seeds at 21 and 41 knots, against 7 and 8 of 10
    # (benchmarks/components.py), and the feasibility tolerance holds the states tighter.
    rows, cols = _defect_pattern(lay)
    n_def = sum((N - 1) * n for N in lay.knots)

    flat = rows * size + cols
    jac = np.zeros((n_def, size))          # entries off the pattern stay zero: one buffer
    fj = model_derivatives(sys)            # f, A, B of a batch of knots (also the strikes' rate)

    def defects(zv):
        check_time()
        parts = [_segment_defects(sys, X, U, T, fj) for X, U, T in lay.unpack(zv)]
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
            so.SetOption(solver.solver_id(), "Major optimality tolerance", opt.optimality_tolerance)
            so.SetOption(solver.solver_id(), "Hessian updates", opt.hessian_updates)
            # no finite-difference check of the derivatives at the first point (one evaluation
            # of ~60 at 21 knots): they are exact, and tests/test_trajopt.py checks them
            so.SetOption(solver.solver_id(), "Verify level", -1)
        else:
            so.SetOption(solver.solver_id(), "max_iter", opt.ipopt_iterations)
            so.SetOption(solver.solver_id(), "max_wall_time", float(remaining))
            so.SetOption(solver.solver_id(), "tol", opt.tolerance)
            so.SetOption(solver.solver_id(), "print_level", 0)
        solve["identity"] = False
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
