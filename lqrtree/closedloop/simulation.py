"""Closed-loop simulation of many initial states at once, with noise and impacts.

Integration is classical RK4 at the controller's sample time with the input held over the step
(how a digital controller runs).  Noise (SPEC §6) is white Gaussian on the velocity coordinates'
derivative, added by Euler–Maruyama: v += sigma * sqrt(dt) * N(0, 1) after each step.  For hybrid
systems each step is checked for a guard crossing, the crossing time is found on the step length by a
bracketed Illinois search (to 1e-11 of the step), the reset applied and the rest of the step
integrated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..integrate import rk4_step
from ..kernels import rk4_kernel
from ..systems.base import System


@dataclass
class Rollout:
    t: np.ndarray          # (T,)
    x: np.ndarray          # (B, T, n)
    u: np.ndarray          # (B, T, m) input applied from t_k to t_k+1
    impacts: np.ndarray    # (B,) number of impacts
    fallen: np.ndarray     # (B,) fell (hybrid) or diverged (non-finite state)
    impact_times: list     # per rollout, the impact times


def rk4_held(sys: System, x: np.ndarray, u: np.ndarray, h) -> np.ndarray:
    """One RK4 step per row with the input held (h: one length, or one per row)."""
    kernel = rk4_kernel(sys) if np.ndim(x) == 2 and np.shape(u) == (len(x), sys.m) else None
    if kernel is not None:            # compiled, the same arithmetic (lqrtree.kernels)
        return kernel(x, u, h)
    h = np.asarray(h)[..., None] if np.ndim(h) else h
    return rk4_step(lambda xx, s: sys.f(xx, u), x, h)


def crossing(sys: System, xa: np.ndarray, ua: np.ndarray, glo: np.ndarray, ghi: np.ndarray,
              dt: float, tol: float = 1e-11, max_iter: int = 60) -> np.ndarray:
    """Fraction s of the step at which the guard along the RK4 step from xa first reaches zero:
    a bracketed Illinois (modified regula falsi) search, kept on the far side of the guard
    (g(s) <= 0) as the state the reset is applied to, to |s - root| < tol.  The guard is smooth
    over a step, so 5-8 evaluations do what bisection took 34 for (each an RK4 step)."""
    lo, hi = np.zeros(len(xa)), np.ones(len(xa))
    glo, ghi = glo.astype(float).copy(), ghi.astype(float).copy()
    side = np.zeros(len(xa), dtype=int)           # which end moved last (Illinois)
    live = np.ones(len(xa), dtype=bool)
    for _ in range(max_iter):
        i = np.nonzero(live)[0]
        if len(i) == 0:
            break
        denom = glo[i] - ghi[i]
        s = np.where(denom > 0, (lo[i] * -ghi[i] + hi[i] * glo[i]) / np.where(denom > 0, denom, 1.0),
                     0.5 * (lo[i] + hi[i]))
        s = np.clip(s, lo[i], hi[i])
        gs = sys.guard(rk4_held(sys, xa[i], ua[i], s * dt))
        below = gs <= 0
        # below: s becomes the far end; the near end's g is halved if it stayed twice (Illinois)
        stay_lo = below & (side[i] == 1)
        stay_hi = ~below & (side[i] == -1)
        glo[i] = np.where(below, np.where(stay_lo, 0.5 * glo[i], glo[i]), gs)
        ghi[i] = np.where(below, gs, np.where(stay_hi, 0.5 * ghi[i], ghi[i]))
        lo[i] = np.where(below, lo[i], s)
        hi[i] = np.where(below, s, hi[i])
        side[i] = np.where(below, 1, -1)
        live[i] = (hi[i] - lo[i] > tol) & (np.abs(gs) > 0)
    return hi


def step_hybrid(sys: System, x: np.ndarray, u: np.ndarray, dt: float):
    """One step with impact handling; returns (x_next, impacted mask, crossing fraction)."""
    xn = rk4_held(sys, x, u, dt)
    g0, g1 = sys.guard(x), sys.guard(xn)
    hit = (g0 > 0) & (g1 <= 0)
    frac = np.ones(len(x))
    if not hit.any():
        return xn, hit, frac
    idx = np.nonzero(hit)[0]
    hi = crossing(sys, x[idx], u[idx], g0[idx], g1[idx], dt)
    xa, ua = x[idx], u[idx]
    xc = rk4_held(sys, xa, ua, hi * dt)
    real = sys.guard_active(xc)
    xplus = sys.reset(xc)
    after = rk4_held(sys, xplus, ua, (1 - hi) * dt)
    xn[idx[real]] = after[real]
    hit[idx[~real]] = False
    frac[idx] = np.where(real, hi, 1.0)
    return xn, hit, frac


def freeze_falls(sys: System, x: np.ndarray, before: np.ndarray, fallen: np.ndarray,
                 stop_on_fall: bool) -> np.ndarray:
    """The states after a step: loops that fell (a fall or a non-finite state) now or before keep
    their state from ``before`` when ``stop_on_fall``; ``fallen`` is updated in place."""
    bad = ~np.all(np.isfinite(x), axis=1) | sys.fallen(x)
    if stop_on_fall:
        x[bad | fallen] = before[bad | fallen]
    fallen |= bad
    return x


def simulate(sys: System, policy, x0: np.ndarray, duration: float, dt: float = 0.01, *,
             sigma: float = 0.0, rng: np.random.Generator | None = None, t0: float = 0.0,
             stop_on_fall: bool = True) -> Rollout:
    """Run ``policy(t, X) -> U`` (batched over rows of X) from the states ``x0`` (B, n).  A policy
    with a ``compiled_rollout`` (a walker's tree policy without re-look-ups) runs noise-free
    rollouts itself, in one compiled loop with this function's arithmetic.  With
    ``stop_on_fall`` a walker that falls stays put: its state frozen, its input held, no strike
    counted (the compiled loop then stops integrating it)."""
    x = np.atleast_2d(np.asarray(x0, float)).copy()
    fast = getattr(policy, "compiled_rollout", None)
    if fast is not None and sigma == 0:
        out = fast(x, duration, dt, t0, stop_on_fall)
        if out is not None:
            return Rollout(*out)
    B = len(x)
    steps = int(round(duration / dt))
    rng = rng or np.random.default_rng(0)
    vel = np.zeros(sys.n, dtype=bool)
    vel[sys.n // 2:] = True
    T = t0 + dt * np.arange(steps + 1)
    xs = np.empty((B, steps + 1, sys.n))
    us = np.zeros((B, steps + 1, sys.m))
    xs[:, 0] = x
    impacts = np.zeros(B, dtype=int)
    times: list[list[float]] = [[] for _ in range(B)]
    fallen = np.zeros(B, dtype=bool)
    for k in range(steps):
        u = policy(T[k], x)
        if stop_on_fall and sys.hybrid and k and fallen.any():
            u[fallen] = us[fallen, k - 1]        # a frozen walker's input is held
        us[:, k] = u
        if sys.hybrid:
            x, hit, frac = step_hybrid(sys, x, u, dt)
            if stop_on_fall:
                hit &= ~fallen                   # and it strikes no more
            impacts += hit
            for i in np.nonzero(hit)[0]:
                times[i].append(T[k] + frac[i] * dt)
        else:
            x = rk4_held(sys, x, u, dt)
        if sigma > 0:
            x[:, vel] += sigma * np.sqrt(dt) * rng.standard_normal((B, int(vel.sum())))
        xs[:, k + 1] = freeze_falls(sys, x, xs[:, k], fallen, stop_on_fall)
    us[:, -1] = us[:, -2] if steps else 0.0
    return Rollout(T, xs, us, impacts, fallen, times)


def run_periods(sys: System, policy, X: np.ndarray, period: float, periods: int, done) -> np.ndarray:
    """Run ``policy`` (with ``select(mask)``) from X period by period, for at most ``periods``;
    after period j, ``done(roll, j)`` marks the loops that have succeeded, which stop there, and
    fallen loops stop as failures.  Returns the success mask."""
    ok = np.zeros(len(X), dtype=bool)
    live, x = np.arange(len(X)), np.asarray(X, float).copy()
    for j in range(periods):
        roll = simulate(sys, policy, x, period, sys.control_dt, t0=j * period)
        fin = done(roll, j) & ~roll.fallen
        ok[live[fin]] = True
        go = ~fin & ~roll.fallen
        live, x = live[go], roll.x[go, -1]
        policy.select(go)
        if not len(live):
            break
    return ok
