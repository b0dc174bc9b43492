"""Closed loops under the tree's tracking law, compiled whole: what ``simulation.simulate`` does
with a :class:`lqrtree.policy.BatchPolicy`, noise-free.  The law at each sample is the one
implementation, :func:`lqrtree.kernels.policy.law` (its oracle: the numpy
:class:`lqrtree.closedloop.Tracker`, which the tests hold these rollouts to).

A walker's loops that never look up again on their own (the verifiers' impact checks, the cycle's
basin, entry by simulation's test rollouts), each in turn, step by step: an impact seen in the
state stream (the expected one's instant estimated from the guard's rate, handed to the law; an
unexpected one looks the state up and enters the funnel found at its refined clock), the law,
then one RK4 step with the strike searched (Illinois) and the reset applied, a fallen loop frozen;
and the strikes a walker's batched call sees (:func:`walker_seen`).  Templates
(:func:`lqrtree.kernels.core.template`): each model's generated module (:mod:`lqrtree.kernels.generate`)
compiles them on its own functions.
"""
from __future__ import annotations

import numpy as np

from ..systems.base import System
from .core import jit, rk4_one, template
from .generate import model_kernels
from .model import active_one, f_one, fallen_one, guard_one, guard_rate_one, reset_one, seen_one
from .policy import deviation, law, lookup_arrays, lookup_one

#: the methods a walker's compiled rollout stands for: a subclass that changes one runs in numpy
_WALKER_METHODS = ("f", "guard", "guard_gradient", "guard_active", "reset", "fallen", "impact_detected")


@template(models="hybrid", inline="always")
def step_hybrid(p, x, u, dt, xn, xc, xplus, k1, k2, k3, k4, y):
    """simulation.step_hybrid of one state into xn; returns (impacted, crossing fraction)."""
    rk4_one(p, x, u, dt, xn, k1, k2, k3, k4, y)
    g0, g1 = guard_one(p, x), guard_one(p, xn)
    if not (g0 > 0 and g1 <= 0):
        return False, 1.0
    # simulation._crossing: bracketed Illinois search, kept on the far side of the guard
    lo, hi, glo, ghi, side = 0.0, 1.0, g0, g1, 0
    for _ in range(60):
        denom = glo - ghi
        s = (lo * -ghi + hi * glo) / denom if denom > 0 else 0.5 * (lo + hi)
        s = min(max(s, lo), hi)
        rk4_one(p, x, u, s * dt, xc, k1, k2, k3, k4, y)
        gs = guard_one(p, xc)
        below = gs <= 0
        if below:
            if side == 1:
                glo = 0.5 * glo
            ghi, hi = gs, s
        else:
            if side == -1:
                ghi = 0.5 * ghi
            glo, lo = gs, s
        side = 1 if below else -1
        if not (hi - lo > 1e-11 and abs(gs) > 0):
            break
    rk4_one(p, x, u, hi * dt, xc, k1, k2, k3, k4, y)
    if not active_one(p, xc):                  # guard_active: e.g. only a swing leg in front strikes
        return False, 1.0
    reset_one(p, xc, xplus)
    rk4_one(p, xplus, u, (1 - hi) * dt, xn, k1, k2, k3, k4, y)
    return True, hi


@template(models="hybrid", inline="always")
def impact_time(p, xp, up, tp, t, xdot):
    """Tracker.impact_time of one loop: the guard of its last pre-impact sample (tp, xp, input up)
    over the guard's rate, clipped to the sample interval [tp, t]."""
    f_one(p, xp, up, xdot)
    rate = guard_rate_one(p, xp, xdot)
    g = guard_one(p, xp)
    dti = -g / rate if rate < 0 else t - tp
    return min(max(tp + dti, tp), t)


@template(models="hybrid", inline="always")
def strike_seen(p, xp, up, tp, known, t, x, expected, xdot):
    """Tracker.__call__'s look at one loop's state stream, from its last sample (tp, xp, input up;
    ``known``: it has one) to this one (t, x): (t_imp, unexpected, hold) -- a strike seen there,
    its instant if the loop's piece ends in one (``expected``; NaN: none seen), else whether it
    was unexpected; the time since the last sample (0 for a loop's first)."""
    t_imp, unexpected = np.nan, False
    if known and seen_one(p, xp, x):
        if expected:
            t_imp = impact_time(p, xp, up, tp, t, xdot)
        else:
            unexpected = True
    return t_imp, unexpected, (max(t - tp, 0.0) if known else 0.0)


@template(inline="always")
def bad_one(p, x):
    """simulation.freeze_falls's test of one state: a fall, or a coordinate not finite."""
    bad = fallen_one(p, x)
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            bad = True
    return bad


@jit(inline="always")
def entry_clock(x, r, fpiece, ft, pint, pflt, rows, sysv, d):
    """BatchPolicy.entry_clock of a walker's state x on flat row r: two Newton steps along the
    nominal's velocity from the row's time, each within a grid step, clamped to the piece."""
    n = x.shape[0]
    cS = 2 * n + (sysv.shape[0] - n) // 2 * (n + 1)
    pc, tau = fpiece[r], ft[r]
    for _ in range(2):
        i0, i1, a = deviation(x, pc, tau, pint, pflt, rows, sysv, d)
        num, den = 0.0, 0.0
        for i in range(n):
            xi = (1 - a) * rows[i0, n + i] + a * rows[i1, n + i]
            sd, sx = 0.0, 0.0
            for j in range(n):
                xj = (1 - a) * rows[i0, n + j] + a * rows[i1, n + j]
                sd += rows[r, cS + i * n + j] * d[j]
                sx += rows[r, cS + i * n + j] * xj
            num += xi * sd
            den += xi * sx
        h = pflt[pc, 2]
        step = min(max(num / max(den, 1e-12), -h), h)
        tau = min(max(tau + step, pflt[pc, 0]), pflt[pc, 1])
    return tau


@template(models="hybrid")
def walker_rollout(p, X, piece, offset, xprev, tprev, uprev, known, t0, dt, steps, lead, freeze,
                   pint, pflt, rows, sysv, imp, fpiece, ft,
                   lx0, lhw, lS, lrho, ltgo, allowed, out_allowed, wrap, by_cost,
                   xs, us, impacts, fallen, itimes, nimp):
    B, n = X.shape
    m = us.shape[2]
    x, xn, xc, xplus = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    k1, k2, k3, k4, y, d = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    u = np.empty(m)
    for i in range(B):
        for j in range(n):
            x[j] = X[i, j]
            xs[i, 0, j] = x[j]
        pc, off, tp, kn = piece[i], offset[i], tprev[i], known[i]
        fell = False
        for k in range(steps):
            t = t0 + dt * k
            # ---- the policy's call (BatchPolicy.__call__, no re-look-up, no entry): an expected
            # impact seen in the state stream re-synchronises the clock (law), an unexpected one
            # enters the funnel looked up
            t_imp, enter, hold = strike_seen(p, xprev[i], uprev[i], tp, kn, t, x, imp[pc], k1)
            for j in range(n):
                xprev[i, j] = x[j]
            tp, kn = t, True
            if enter:
                r = lookup_one(x, lx0, lhw, lS, lrho, ltgo, allowed, out_allowed, wrap, by_cost)
                pc = fpiece[r]
                off = entry_clock(x, r, fpiece, ft, pint, pflt, rows, sysv, d) - t
            pc, off, _ = law(t, x, pc, off, t_imp, True, np.inf, lead * hold, pint, pflt, rows, sysv, d, u)
            for j in range(m):
                uprev[i, j] = u[j]
                us[i, k, j] = u[j]
            # ---- the step (simulation.simulate)
            hit, frac = step_hybrid(p, x, u, dt, xn, xc, xplus, k1, k2, k3, k4, y)
            if hit:
                impacts[i] += 1
                itimes[i, nimp[i]] = t + frac * dt
                nimp[i] += 1
            bad = bad_one(p, xn)
            if not (freeze and (bad or fell)):
                for j in range(n):
                    x[j] = xn[j]
            fell = fell or bad
            for j in range(n):
                xs[i, k + 1, j] = x[j]
            if fell and freeze:
                # a frozen loop stays put, its input held and no strike counted: the rest of its
                # rollout is known without integrating it (simulate does the same)
                for kk in range(k + 2, steps + 1):
                    for j in range(n):
                        xs[i, kk, j] = x[j]
                for kk in range(k + 1, steps):
                    for j in range(m):
                        us[i, kk, j] = u[j]
                break
        piece[i], offset[i], tprev[i], known[i] = pc, off, tp, kn
        fallen[i] = fell
        if steps:
            for j in range(m):
                us[i, steps, j] = us[i, steps - 1, j]


@template(models="hybrid")
def walker_seen(p, t, X, piece, xprev, tprev, uprev, imp, new, t_imp, hold):
    """Tracker.__call__'s first part for B walker loops, in its arithmetic: a strike seen between
    a loop's last sample and this one sets ``t_imp`` (its instant; NaN: none) if its piece ends in
    one, else makes the loop ``new`` (it looks up again); ``hold``: the time since the last sample
    (0 for a loop's first); ``xprev`` and ``tprev`` become this sample."""
    xdot = np.empty(X.shape[1])
    for b in range(X.shape[0]):
        # a loop not yet placed on a piece looks for no strike (its piece: none)
        ti, unexpected, hold[b] = strike_seen(p, xprev[b], uprev[b], tprev[b], np.isfinite(xprev[b]).all(),
                                              t[b], X[b], not new[b] and imp[piece[b]], xdot)
        t_imp[b] = np.nan if new[b] else ti
        new[b] = new[b] or unexpected
        xprev[b] = X[b]
        tprev[b] = t[b]


def walker_seen_kernel(tr):
    """``seen(t, X, new) -> (t_imp, hold)`` (:func:`walker_seen` on the loops of the tracker
    ``tr``: its x_prev and t_prev updated in place, ``new`` too), or None where numba is off or the
    model is not all derived."""
    sys = tr.sys
    mk = model_kernels(sys, *_WALKER_METHODS) if sys.hybrid else None
    if mk is None:
        return None
    p, imp = sys.parameter_vector, np.ascontiguousarray(tr.impact, bool)

    def seen(t, X, new):
        t_imp, hold = np.empty(len(X)), np.empty(len(X))
        mk.walker_seen(p, t, X, tr.piece, tr.x_prev, tr.t_prev, tr.u_prev, imp, new, t_imp, hold)
        return t_imp, hold

    return seen


def walker_rollout_kernel(tr, arrays):
    """``run(X, piece, offset, x_prev, t_prev, u_prev, t0, duration, dt, lead, freeze) ->
    (T, xs, us, impacts, fallen, impact_times)`` (``lead``: the feed-forward fraction of a sample;
    ``freeze``: a fallen loop stays put) for a hybrid model's own dynamics on the chain of the
    tracker ``tr`` (its :class:`TrackingArrays` ``arrays``: a system with the base wrap and
    saturation), updating the loops' piece, offset, x_prev, t_prev and u_prev in place; None where
    numba is off or the model is not all derived."""
    sys = tr.sys
    mk = model_kernels(sys, *_WALKER_METHODS) if sys.hybrid else None
    if mk is None:
        return None
    fl, p = tr.fl, sys.parameter_vector
    c = np.ascontiguousarray
    fixed = (*arrays, c(tr.impact, bool), c(fl.piece, np.int64), c(fl.t, float)) + lookup_arrays(tr)

    def run(X, piece, offset, x_prev, t_prev, u_prev, t0, duration, dt, lead, freeze=True):
        X = c(X, float)
        B, n = X.shape
        steps = int(round(duration / dt))
        known = np.all(np.isfinite(x_prev), axis=1)
        xs = np.empty((B, steps + 1, n))
        us = np.zeros((B, steps + 1, sys.m))
        impacts, fallen = np.zeros(B, dtype=np.int64), np.zeros(B, dtype=bool)
        itimes, nimp = np.empty((B, max(steps, 1))), np.zeros(B, dtype=np.int64)
        mk.walker_rollout(p, X, piece, offset, x_prev, t_prev, u_prev, known, float(t0), float(dt),
                          steps, float(lead), bool(freeze), *fixed,
                          xs, us, impacts, fallen, itimes, nimp)
        T = t0 + dt * np.arange(steps + 1)
        times = [itimes[b, :nimp[b]].tolist() for b in range(B)]
        return T, xs, us, impacts, fallen, times

    return run
