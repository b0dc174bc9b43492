"""The ``sampling`` verifier: the Lyapunov conditions (V-dot <= rho-dot on the funnel's boundary,
true dynamics, saturation included) checked at many sampled points of each grid time's boundary
ellipsoid; rho found backwards in time by bisection, interval by interval.  No SDP: fast, not a
proof between the sampled points."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..kernels import sampling_kernel
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .certificate import Branch, Certificate
from .geometry import boundary_points, closed_loop_vdot, unit_directions
from .hybrid import through_strikes
from .options import VerifierOptions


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


def sampling_certificate(branch: Branch) -> Certificate:
    """The ``sampling`` certifier's levels: :func:`sampling_rho` on each piece, through a strike
    by the rollouts through the real strike (:func:`lqrtree.funnels.hybrid.through_strikes`)."""
    return through_strikes(branch, "sampling", sampling_rho)
