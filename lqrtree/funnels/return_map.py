"""Certificates of the cycle's core, the set the closed loop maps into itself over a period: sampled
rollouts of the return map (:func:`return_map_ok`, :func:`cycle_funnel`), and sums of squares on
the degree-2 Taylor model of the continuous closed loop's return map (:func:`sos_return_map_level`)."""
from __future__ import annotations

import numpy as np

from ..closedloop.chain import Chain
from ..closedloop.tracking import Tracker
from ..control import GridSolution
from ..systems.base import System
from .certificate import Certificate, Stats
from .geometry import boundary_points, ellipsoid_samples, unit_directions
from .sos.jump import sos_jump_bound


def return_map_ok(sys: System, sol: GridSolution, c: float, opts, rng: np.random.Generator,
                  stride: int = 3, per_start: int = 24,
                  after_fraction: float = 0.5) -> tuple[bool, dict]:
    """Does the closed loop map the cycle funnel {V <= c} into itself through the next impact?

    States on the boundary and inside the funnel at every ``stride``-th grid time are run, under
    the tree policy's own impact handling (impact seen from the state stream, clock re-synchronised),
    until a short while after their next heel strike; each must strike once, not fall, and be
    inside the funnel at its clock then.  A sampled certificate of the return map, not a proof."""
    G = len(sol.t)
    T = sol.t[-1] - sol.t[0]
    starts = np.arange(0, G - 1, stride)
    X, k0 = [], []
    for k in starts:
        nb = per_start * 2 // 3
        pts = np.concatenate([boundary_points(sol.S[k], c, unit_directions(sys.n, nb, rng)[2 * sys.n:]),
                              ellipsoid_samples(sol.S[k], c, per_start - nb + 2 * sys.n, rng)])
        X.append(sol.x0[k] + pts)
        k0.append(np.full(len(pts), k))
    X, k0 = np.concatenate(X), np.concatenate(k0)
    keep = sys.admissible(X)
    X, k0 = X[keep], k0[keep]
    dt = sys.control_dt
    after = after_fraction * T
    roll = Tracker(Chain.loop(sys, sol, np.full(G, c))).run(X, k0, 1.2 * T + after, dt)
    first = np.array([ts[0] if ts else np.inf for ts in roll.impact_times])
    struck = np.isfinite(first) & (first + after <= roll.t[-1])
    e = np.where(struck, np.round((np.where(struck, first, 0) + after) / dt).astype(int), 0)
    e = np.minimum(e, len(roll.t) - 1)
    xe = roll.x[np.arange(len(X)), e]
    tau = roll.t[e] - first              # the clock the policy re-synchronised at the strike
    g = np.clip(tau / (sol.t[1] - sol.t[0]), 0, G - 2)
    i0 = g.astype(int)
    a = (g - i0)[:, None]
    x0 = (1 - a) * sol.x0[i0] + a * sol.x0[i0 + 1]
    d = sys.wrap(xe - x0)
    V = np.einsum("bi,bij,bj->b", d, sol.S[i0], d)
    # exactly one heel strike before the check (a second one within `after` would be a stumble)
    n_before = np.array([sum(1 for s in ts if s <= roll.t[ee]) for ts, ee in zip(roll.impact_times, e)])
    ok = struck & ~roll.fallen & (n_before == 1) & (V <= c)
    return bool(ok.all()), {"states": int(len(X)), "failed": int((~ok).sum()),
                            "max_V_over_c": float(np.max(np.where(struck, V, np.inf)) / c)}


def cycle_funnel(sys: System, sol: GridSolution, opts, rng: np.random.Generator,
                 levels: tuple[float, ...] = (0.1, 0.05, 0.025, 0.012, 0.006)) -> Certificate:
    """The core's certificate, rho^l of the limit cycle on the funnel shape ``sol.S`` (see
    :func:`lqrtree.goal.riccati.cycle_shape`): the largest of ``levels`` whose constant funnel
    :func:`return_map_ok` certifies on two independent draws of states.  A scan, not a bisection:
    below ~5e-3 the 1 kHz hold's own error after a step is no longer small against the level, so
    passing is not monotone in the level."""
    seen = np.zeros(3, int)                 # states, failed, draws
    for c in levels:
        for _ in range(2):
            ok, info = return_map_ok(sys, sol, c, opts, rng)
            seen += (info["states"], info["failed"], 1)
            if not ok:
                break
        if ok:
            return Certificate("return-map sampling", [np.full(len(sol.t), c)],
                               stats=Stats(states=int(seen[0]), failed=int(seen[1]), rounds=int(seen[2])))
    raise RuntimeError(f"the cycle's funnel fails its return-map check at every level down to {levels[-1]:g}")


def return_map(sys: System, sol: GridSolution, X: np.ndarray, rtol: float = 1e-11) -> np.ndarray:
    """The cycle's return map for the continuous closed loop: from post-impact states X (the clock
    at 0) under the TVLQR about the Hermite nominal (extended along its end velocity, as the
    policy does for a late strike) to the next heel strike, through the reset."""
    from scipy.integrate import solve_ivp
    from scipy.interpolate import CubicHermiteSpline, interp1d
    t = sol.t - sol.t[0]
    T = t[-1]
    nominal = CubicHermiteSpline(t, sol.x0, sol.xd0, axis=0)
    u0_at = interp1d(t, sol.u0, axis=0)          # piecewise linear, as the policy's inputs and gains
    K_at = interp1d(t, sol.K, axis=0)

    def rhs(tau, x):
        if tau <= T:
            x0, u0, K = nominal(tau), u0_at(tau), K_at(tau)
        else:
            x0, u0, K = sol.x0[-1] + (tau - T) * sol.xd0[-1], sol.u0[-1], sol.K[-1]
        u = sys.saturate(u0 - K @ (x - x0))
        return sys.f(x, u)

    def strike(tau, x):
        return sys.guard(x) if (tau > 0.5 * T and sys.guard_active(x)) else 1.0
    strike.terminal, strike.direction = True, -1
    out = np.empty_like(np.atleast_2d(X), dtype=float)
    for i, x in enumerate(np.atleast_2d(X)):
        r = solve_ivp(rhs, (0.0, 1.5 * T), x, events=strike, rtol=rtol, atol=rtol, method="DOP853")
        if not r.t_events[0].size:
            raise RuntimeError("no heel strike within 1.5 periods of the return map's start")
        out[i] = sys.reset(r.y_events[0][0])
    return out


def return_map_taylor(sys: System, sol: GridSolution, eps: float = 1e-4):
    """(P(x0+), J, H): the return map (:func:`return_map`) at the cycle's post-impact state, its
    Jacobian and second derivatives, by central differences (one batch of 1 + 2n + 4 n^2 runs)."""
    n = sys.n
    x = sol.x0[0]
    E = eps * np.eye(n)
    pts = [x] + [x + s * E[j] for j in range(n) for s in (1, -1)]
    pts += [x + a * E[j] + b * E[k] for j in range(n) for k in range(n) for a in (1, -1) for b in (1, -1)]
    Y = return_map(sys, sol, np.array(pts))
    P0 = Y[0]
    J = np.stack([(Y[1 + 2 * j] - Y[2 + 2 * j]) / (2 * eps) for j in range(n)], axis=1)
    H = np.empty((n, n, n))
    base = 1 + 2 * n
    for j in range(n):
        for k in range(n):
            q = Y[base + 4 * (j * n + k): base + 4 * (j * n + k) + 4]      # (+,+), (+,-), (-,+), (-,-)
            H[:, j, k] = (q[0] - q[1] - q[2] + q[3]) / (4 * eps * eps)
    return P0, J, 0.5 * (H + np.swapaxes(H, 1, 2))


def sos_return_map_level(sys: System, sol: GridSolution, S0: np.ndarray, sampled: Certificate, opts,
             steps: int = 8) -> Certificate:
    """The ``sos`` certifier's own certificate of the core: the largest level c at most
    ``sampled``'s (the return-map sampling's) at which sums of squares certify that the cycle's
    return map (:func:`return_map_taylor`: flow, strike and reset, its degree-2 Taylor polynomial)
    maps the post-impact slice {V_0 <= c} on the guard into itself
    (:func:`lqrtree.funnels.sos.jump.sos_jump_bound`, one SDP per level), by bisection in log c;
    RuntimeError when not even a thousandth of the sampled level is certified."""
    c_max = sampled.level
    taylor = return_map_taylor(sys, sol)
    x = sol.x0[0]

    def ratio(c):
        return sos_jump_bound(sys, x, S0, c, x, S0, opts, taylor=taylor) / c

    tried = [ratio(c_max)]
    if tried[-1] > 1:
        lo, hi = np.log(c_max * 1e-3), np.log(c_max)
        tried.append(ratio(np.exp(lo)))
        if tried[-1] > 1:
            raise RuntimeError("SoS certifies no level of the cycle's return map")
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            tried.append(ratio(np.exp(mid)))
            lo, hi = (mid, hi) if tried[-1] <= 1 else (lo, mid)
        c_max = float(np.exp(lo))
    return Certificate("return-map sampling and sos (return map)", [np.full(len(sol.t), float(c_max))],
                       stats=Stats(sampled.stats.states, sampled.stats.failed, sampled.stats.rounds + len(tried)))
