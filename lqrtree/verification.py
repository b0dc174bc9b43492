"""Verifiers that certify (or estimate) funnel sizes rho(t).

* ``sampling``  — the Lyapunov conditions (V̇ <= ρ̇ on the boundary, true dynamics, saturation
  included) checked at many points of each grid time's boundary ellipsoid; rho found backwards in
  time by bisection, interval by interval.  No SDP: fast, not a proof between the sampled points.
* ``simulation`` — Reist & Tedrake (2010): start with a large funnel, simulate the closed loop
  from states drawn inside it, and shrink it to exclude every rollout that misses the end set.
* ``sos`` — sums of squares on a Taylor model (see :mod:`lqrtree.sos`).

Every verifier returns a rho array on the branch grid with rho[-1] = the end set's level.  The
planner and the cycle's goal reach them by name through :mod:`lqrtree.funnels.verifiers`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .control import GridSolution
from .funnel import boundary_points, closed_loop_vdot, ellipsoid_samples, unit_directions
from .integrate import rk4_step
from .kernels import sampling_kernel
from .stopping import NEVER, StopCondition
from .systems.base import System


@dataclass
class VerifierOptions:
    """Documented defaults of the verifiers."""

    directions: int = 256        #: boundary directions per grid time (sampling verifier)
    bisection_steps: int = 30
    growth: float = 4.0          #: rho(t_k) <= growth * rho(t_k+1): bounds the bisection bracket
    rho_floor: float = 1e-6      #: funnels whose start level is below this are rejected
    sim_samples: int = 200       #: rollouts per round (simulation verifier)
    sim_rounds: int = 30
    sim_rho_init: float = 1e3    #: the large initial funnel level (simulation verifier)
    shrink: float = 0.99         #: a failed rollout's states are excluded with this factor
    goal_radii: int = 60         #: radii scanned per direction for the goal region of attraction
    goal_rho_max: float = 1e3
    goal_horizon_s: float = 5.0  #: rollout length for the goal (simulation verifier)
    impact_window: float = 0.1   #: fraction of a piece simulated on each side of an impact
    impact_samples: int = 200    #: states per start time of the impact check
    #: bisection steps in log c of a pre-impact piece's end level (hybrid_rho): 7 narrow a bracket
    #: of ~1e6 to ~11 % of the level, at half the impact checks of 14 (the walker's builds spent
    #: 82-91 % of their time verifying)
    level_bisection_steps: int = 7
    # sos verifier (lqrtree.sos)
    sos_taylor_degree: int = 3   #: degree of the Taylor model of the closed loop
    sos_time_stride: int = 4     #: SOS conditions at every this-many-th grid point (and the last)
    sos_multiplier_degree: int = 2       #: degree of the boundary multiplier (branches)
    sos_goal_multiplier_degree: int = 4  #: degree of the multiplier of Vdot (goal; Drake's choice)
    sos_saturation: str = "regions"      #: "regions" (Tedrake 2010 split) or "slab"
    sos_rel_tol: float = 0.02    #: relative precision of each sampled time's level search
    sos_search_steps: int = 10   #: SDPs per sampled time in the level search (at most)
    sos_solver: str = "auto"     #: auto (Mosek if licensed, else Clarabel; CSDP fall-back) or a name
    sos_defect_margin: bool = True       #: bound the nominal's defect between sampled times
    sos_interpolation: str = "exponential"   #: rho between sampled times: "exponential" or "linear"


# ------------------------------------------------------------------------------------------
# sampling verifier
# ------------------------------------------------------------------------------------------
def _vdot_at(sys: System, sol: GridSolution, k: int, pts: np.ndarray) -> np.ndarray:
    return closed_loop_vdot(sys, pts, sol.x0[k], sol.u0[k], sol.xd0[k], sol.S[k], sol.Sdot[k], sol.K[k])


def sampling_rho(sys: System, sol: GridSolution, rho_final: float, opt: VerifierOptions,
                 rng: np.random.Generator, stop: StopCondition = NEVER) -> np.ndarray:
    """Largest piecewise-linear rho (backwards, interval by interval) with
    V̇ <= ρ̇ at sampled boundary points of both ends of every grid interval.  Raises
    :class:`lqrtree.stopping.Stopped` between intervals once ``stop`` holds."""
    G = len(sol.t)
    dirs = unit_directions(sys.n, opt.directions, rng)
    unit = boundary_points(sol.S, 1.0, dirs)            # (G, k, n) points with V = 1
    rho = np.empty(G)
    rho[-1] = rho_final
    interval = sampling_kernel(sys, sol, unit)       # the same rule, compiled (None: numpy)
    for k in range(G - 2, -1, -1):
        stop.check()
        h = sol.t[k + 1] - sol.t[k]
        r1 = rho[k + 1]
        if r1 <= 0:
            rho[:k + 1] = 0.0
            break
        if interval is not None:
            rho[k] = interval(k, r1, h, opt.growth, opt.bisection_steps)
            if rho[k] <= 0:
                rho[:k + 1] = 0.0
                break
            continue
        vd1 = np.max(_vdot_at(sys, sol, k + 1, np.sqrt(r1) * unit[k + 1]))
        # the far end's condition V̇(t_k+1) <= (r1 - r0)/h caps r0 directly
        cap = r1 - h * vd1 if vd1 > 0 else opt.growth * r1
        cap = min(cap, opt.growth * r1)

        def ok(r0: float) -> bool:
            rdot = (r1 - r0) / h
            return bool(np.max(_vdot_at(sys, sol, k, np.sqrt(r0) * unit[k])) <= rdot)

        if cap <= 0:
            rho[:k + 1] = 0.0
            break
        if ok(cap):
            rho[k] = cap
            continue
        lo, hi = 0.0, cap
        for _ in range(opt.bisection_steps):
            mid = 0.5 * (lo + hi)
            if ok(mid):
                lo = mid
            else:
                hi = mid
        rho[k] = lo
    return rho


def sampling_goal_rho(sys: System, x0: np.ndarray, u0: np.ndarray, S: np.ndarray, K: np.ndarray,
                      opt: VerifierOptions, rng: np.random.Generator) -> float:
    """Largest rho with V̇ < 0 at every sampled state of {0 < V <= rho} (radial scan)."""
    dirs = unit_directions(sys.n, opt.directions, rng)
    unit = boundary_points(S, 1.0, dirs)                         # (k, n)
    levels = np.geomspace(1e-4, opt.goal_rho_max, opt.goal_radii)
    pts = np.sqrt(levels)[:, None, None] * unit[None]            # (L, k, n)
    zeros = np.zeros((sys.n, sys.n))
    vd = closed_loop_vdot(sys, pts, x0, u0, np.zeros(sys.n), S, zeros, K)
    bad = np.any(vd >= 0, axis=1)
    if not bad.any():
        return float(levels[-1])
    first = int(np.argmax(bad))
    if first == 0:
        return 0.0
    # refine between the last good level and the first bad one
    lo, hi = levels[first - 1], levels[first]
    for _ in range(opt.bisection_steps):
        mid = np.sqrt(lo * hi)
        if np.any(closed_loop_vdot(sys, np.sqrt(mid) * unit, x0, u0, np.zeros(sys.n), S, zeros, K) >= 0):
            hi = mid
        else:
            lo = mid
    return float(lo)


# ------------------------------------------------------------------------------------------
# simulation verifier (falsification by rollouts)
# ------------------------------------------------------------------------------------------
def _rollout_branch(sys: System, sol: GridSolution, X: np.ndarray, k0: np.ndarray) -> np.ndarray:
    """Closed-loop RK4 rollouts along one segment's grid from grid index k0 (per state) to the end.
    Returns the states at every grid index (B, G, n); entries before k0 are NaN."""
    B, n = X.shape
    G = len(sol.t)
    out = np.full((B, G, n), np.nan)
    out[np.arange(B), k0] = X
    x = X.copy()
    h = sol.t[1] - sol.t[0]
    for k in range(int(k0.min()), G - 1):
        active = k0 <= k
        xa = x[active]

        def fcl(xx, a):
            # gains interpolated linearly across the step (a in [0, 1])
            x0 = (1 - a) * sol.x0[k] + a * sol.x0[k + 1]
            u0 = (1 - a) * sol.u0[k] + a * sol.u0[k + 1]
            Kk = (1 - a) * sol.K[k] + a * sol.K[k + 1]
            u = sys.saturate(u0 - sys.wrap(xx - x0) @ Kk.T)
            return sys.f(xx, u)

        x[active] = rk4_step(fcl, xa, h)
        out[active, k + 1] = x[active]
    return out


def simulation_rho(sys: System, sol: GridSolution, rho_final: float, opt: VerifierOptions,
                   rng: np.random.Generator, stop: StopCondition = NEVER) -> np.ndarray:
    """Reist & Tedrake: shrink a large funnel until a whole round of rollouts from inside it ends
    inside the end set.  Raises :class:`lqrtree.stopping.Stopped` between rounds once ``stop``
    holds."""
    G = len(sol.t)
    rho = np.full(G, opt.sim_rho_init)
    rho[-1] = rho_final
    for _ in range(opt.sim_rounds):
        stop.check()
        k0 = rng.integers(0, G - 1, size=opt.sim_samples)
        X = np.empty((opt.sim_samples, sys.n))
        for i, k in enumerate(k0):
            X[i] = sol.x0[k] + ellipsoid_samples(sol.S[k], rho[k], 1, rng)[0]
        paths = _rollout_branch(sys, sol, X, k0)
        d = sys.wrap(paths - sol.x0[None])
        V = np.einsum("bgi,gij,bgj->bg", d, sol.S, d)
        ok = np.isfinite(V[:, -1]) & (V[:, -1] <= rho_final)
        if ok.all():
            return rho
        bad = V[~ok]
        # exclude every state of a failed rollout that lay inside the funnel
        inside = np.where(np.isfinite(bad) & (bad <= rho[None]), bad, np.inf)
        rho = np.minimum(rho, opt.shrink * inside.min(axis=0))
        rho[-1] = rho_final
    return rho


def simulation_goal_rho(sys: System, x0: np.ndarray, u0: np.ndarray, S: np.ndarray, K: np.ndarray,
                        opt: VerifierOptions, rng: np.random.Generator, dt: float = 0.01) -> float:
    """Largest level such that every rollout started inside converges (falsification)."""
    rho = opt.goal_rho_max
    # long enough for the slowest mode of the linear loop to bring V down by e^-16, so that the
    # convergence test below is about the nonlinear loop, not the horizon (the cart-pole's slowest
    # pair, -0.53 s^-1, leaves V at 0.5 % of its start after 5 s: every state "failed")
    A, B = sys.jacobians(x0, u0)
    slow = float(np.max(np.linalg.eigvals(A - B @ K).real))
    horizon = opt.goal_horizon_s if slow >= 0 else max(opt.goal_horizon_s, 8.0 / -slow)
    steps = int(horizon / dt)

    def fcl(xx, s):
        return sys.f(xx, sys.saturate(u0 - sys.wrap(xx - x0) @ K.T))

    for _ in range(opt.sim_rounds):
        X = x0 + ellipsoid_samples(S, rho, opt.sim_samples, rng)
        V0 = np.einsum("bi,ij,bj->b", X - x0, S, X - x0)
        x = X.copy()
        for _ in range(steps):
            x = rk4_step(fcl, x, dt)
        d = sys.wrap(x - x0)
        Vf = np.einsum("bi,ij,bj->b", d, S, d)
        # converged: ended well inside, at a small fraction of where it started
        ok = np.isfinite(Vf) & (Vf <= 1e-3 * np.maximum(V0, 1e-9) + 1e-6)
        if ok.all():
            return float(rho)
        rho = opt.shrink * float(V0[~ok].min())
    return float(rho)


# ------------------------------------------------------------------------------------------
# through an impact (hybrid systems)
# ------------------------------------------------------------------------------------------
def impact_window_ok(sys: System, A: GridSolution, rhoA: np.ndarray, B: GridSolution, rhoB: np.ndarray,
                     opt: VerifierOptions, rng: np.random.Generator) -> bool:
    """States of A's funnel shortly before its impact, run through the real impact (guard found by
    root-finding, the reset map) under the tree controller's own impact handling, must lie in B's
    funnel afterwards.  A is B for a limit cycle.  The V̇ conditions cannot speak for this part:
    off-nominal states strike early or late, and the reset is nonlinear."""
    from .policy import BatchPolicy
    from .simulation import simulate
    from .tree import Piece, Tree
    cycle = A is B
    pieces = [Piece(A, rhoA, 0, next_piece=0 if cycle else 1, next_index=0, impact=True)]
    if not cycle:
        pieces.append(Piece(B, rhoB, 0, next_piece=1, next_index=len(B.t) - 1))
    mini = Tree(sys, pieces)
    GA, GB = len(A.t), len(B.t)
    h = A.t[1] - A.t[0]
    w_pre = max(2, int(round(opt.impact_window * (GA - 1))))
    w_post = max(1, min(int(round(opt.impact_window * (GB - 1))), GB - 2))
    fl = mini.flat()
    pol = BatchPolicy(mini, relookup=False)      # reset for each start time below
    for k0 in sorted({GA - 1 - w_pre, GA - 1 - w_pre // 2, GA - 2}):
        if k0 < 0 or rhoA[k0] <= 0:
            return False
        M = opt.impact_samples
        X = A.x0[k0] + np.concatenate([
            ellipsoid_samples(A.S[k0], rhoA[k0], M // 2, rng),
            boundary_points(A.S[k0], rhoA[k0], unit_directions(sys.n, M - M // 2 - 2 * sys.n, rng))])
        X = X[sys.admissible(X)]          # a foot below the ground is no state to certify
        pol.reset(len(X))
        pol.start_at(np.full(len(X), fl.offsets[0] + k0))
        duration = (GA - 1 - k0 + w_post) * h
        dt = min(sys.control_dt, h)
        steps = max(1, int(np.ceil(duration / dt)))
        roll = simulate(sys, pol, X, steps * dt, dt)
        xe = roll.x[:, -1]
        # where each closed loop stands on its own clock after the run
        pol(roll.t[-1], xe)
        tau = roll.t[-1] + pol.offset
        i0, i1, a = pol.rows_at(tau)
        x0 = (1 - a[:, None]) * fl.x0[i0] + a[:, None] * fl.x0[i1]
        d = sys.wrap(xe - x0)
        V = np.einsum("bi,bij,bj->b", d, fl.S[i0], d)
        rho = (1 - a) * fl.rho[i0] + a * fl.rho[i1]
        struck = roll.impacts >= 1
        ok = struck & ~roll.fallen & (V <= rho)
        if not cycle:
            ok &= pol.piece == 1
        if not ok.all():
            return False
    return True


def sos_jump_ok(sys: System, A: GridSolution, rhoA: np.ndarray, B: GridSolution, rhoB: np.ndarray,
                opt: VerifierOptions) -> bool:
    """The ``sos`` verifier's jump condition: every slice of A's last ``impact_window`` that meets
    the guard maps, through the reset's Taylor polynomial, into B's funnel at its start (where the
    policy restarts its clock at a strike, early or late), certified by one SDP per slice
    (:func:`lqrtree.sos.sos_jump_bound`)."""
    from .sos import sos_jump_bound
    G = len(A.t)
    w = max(2, int(round(opt.impact_window * (G - 1))))
    for k in range(G - 1 - w, G):
        if rhoA[k] <= 0:
            return False
        if sos_jump_bound(sys, A.x0[k], A.S[k], float(rhoA[k]), B.x0[0], B.S[0], opt) > rhoB[0]:
            return False
    return True


def hybrid_rho(sys: System, A: GridSolution, B: GridSolution, rhoB: np.ndarray | None,
               opt: VerifierOptions, rng: np.random.Generator, c_range: tuple[float, float],
               piece_rho=None, jump_ok=None, stop: StopCondition = NEVER) -> np.ndarray:
    """rho on the pre-impact piece A: the largest end level c (bisection in log c) whose funnel,
    found backwards within the mode by ``piece_rho(A, c)`` (default: the sampling conditions;
    the planner passes the build's verifier), passes the impact check into B's funnel.
    ``rhoB=None`` means a limit cycle (B is A and its funnel is the one being sized).
    ``jump_ok(sys, A, rhoA, B, rhoB, opt)``: the verifier's own jump condition, checked first
    (:meth:`lqrtree.funnels.verifiers.Verifier.jump_ok`; the ``sos`` verifier's is
    :func:`sos_jump_ok`); the rollouts through the real strike then guard what it does not cover
    (strikes later than the nominal's).
    Raises :class:`lqrtree.stopping.Stopped` between levels once ``stop`` holds."""
    lo, hi = np.log(c_range[0]), np.log(c_range[1])
    best = None
    if piece_rho is None:
        def piece_rho(sol, c):
            return sampling_rho(sys, sol, c, opt, rng, stop)

    def ok(c):
        stop.check()
        try:
            rA = piece_rho(A, c)
        except RuntimeError:             # e.g. an SoS program that certifies nothing at this c
            return None
        if not rA[0] > opt.rho_floor:
            return None
        if jump_ok is not None and not jump_ok(sys, A, rA, B, rA if rhoB is None else rhoB, opt):
            return None
        return rA if impact_window_ok(sys, A, rA, B, rA if rhoB is None else rhoB, opt, rng) else None

    r = ok(np.exp(hi))
    if r is not None:
        return r
    for _ in range(opt.level_bisection_steps):
        mid = 0.5 * (lo + hi)
        r = ok(np.exp(mid))
        if r is not None:
            lo, best = mid, r
        else:
            hi = mid
    if best is None:
        r = ok(np.exp(lo))
        if r is None:
            raise RuntimeError("no funnel level passes the impact check")
        best = r
    return best


def end_set_hits(sys: System, sol: GridSolution, rho: np.ndarray, rho_final: float, k: int,
                 rng: np.random.Generator) -> np.ndarray:
    """Soundness probe of one branch's funnel: k states drawn uniformly inside it at uniformly
    random grid times (where rho > 0), simulated without noise along the branch; True where the
    rollout ends in the end set {V <= rho_final}."""
    G = len(sol.t)
    valid = np.nonzero(rho[:G - 1] > 0)[0]
    if len(valid) == 0:
        return np.zeros(0, dtype=bool)
    k0 = valid[rng.integers(0, len(valid), size=k)]
    X = np.stack([sol.x0[j] + ellipsoid_samples(sol.S[j], rho[j], 1, rng)[0] for j in k0])
    end = _rollout_branch(sys, sol, X, k0)[:, -1]
    d = sys.wrap(end - sol.x0[-1])
    return np.einsum("bi,ij,bj->b", d, sol.S[-1], d) <= rho_final * (1 + 1e-6)
