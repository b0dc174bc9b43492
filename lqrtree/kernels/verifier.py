"""The sampling verifier's level search (lqrtree.funnels.sampling.sampling_rho), compiled per
model (templates: :func:`lqrtree.kernels.core.template`)."""
from __future__ import annotations

import numpy as np

from .core import template
from .generate import model_kernels
from .model import f_one


# One grid interval's bisection evaluates V̇ at a few hundred boundary points some 30 times; with
# numpy each evaluation is a dozen whole-array operations on (k, n) arrays, and their per-call
# overhead was most of a walker build's time (docs/results.md, the walker's build compiled).

@template(inline="always")
def vdot_one(p, z, s, x0, u0, xd0, S, Sdot, K, ulo, uhi, xb, y, u, xdot):
    """V̇ at xbar = s z (funnel.closed_loop_vdot of one state, one input):
    2 xbar' S (f(x0 + xbar, sat(u0 - K xbar)) - xd0) + xbar' Sdot xbar."""
    n, m = z.shape[0], u.shape[0]
    for j in range(n):
        xb[j] = s * z[j]
    for i in range(m):
        ui = u0[i]
        for j in range(n):
            ui -= K[i, j] * xb[j]
        u[i] = min(max(ui, ulo[i]), uhi[i])
    for j in range(n):
        y[j] = x0[j] + xb[j]
    f_one(p, y, u, xdot)
    v = 0.0
    for a in range(n):
        sa, da = 0.0, 0.0
        for b in range(n):
            sa += S[a, b] * (xdot[b] - xd0[b])
            da += Sdot[a, b] * xb[b]
        v += xb[a] * (2.0 * sa + da)
    return v


@template()
def max_vdot(p, unit, s, x0, u0, xd0, S, Sdot, K, ulo, uhi):
    """max of V̇ over the points s z, z the rows of ``unit``; +inf if any is NaN."""
    n, m = unit.shape[1], u0.shape[0]
    best = -np.inf
    xb, y, u, xdot = np.empty(n), np.empty(n), np.empty(m), np.empty(n)
    for i in range(unit.shape[0]):
        v = vdot_one(p, unit[i], s, x0, u0, xd0, S, Sdot, K, ulo, uhi, xb, y, u, xdot)
        if v != v:
            return np.inf
        best = max(best, v)
    return best


@template()
def vdot_below(p, unit, s, x0, u0, xd0, S, Sdot, K, ulo, uhi, thr, order):
    """Whether V̇ <= thr at every point s z (NaN fails), as ``max_vdot(...) <= thr``; looks at the
    point that failed last first (``order[0]``, moved there on a failure) and stops at a failure."""
    n, m = unit.shape[1], u0.shape[0]
    xb, y, u, xdot = np.empty(n), np.empty(n), np.empty(m), np.empty(n)
    for r in range(unit.shape[0]):
        i = order[r]
        v = vdot_one(p, unit[i], s, x0, u0, xd0, S, Sdot, K, ulo, uhi, xb, y, u, xdot)
        if not v <= thr:
            order[r] = order[0]
            order[0] = i
            return False
    return True


@template()
def sampling_interval(p, unit, X0, U0, XD0, S, Sdot, K, k, r1, h, growth, steps, ulo, uhi):
    """rho at grid time k given rho(t_k+1) = r1 (sampling_rho's step, same rule)."""
    vd1 = max_vdot(p, unit[k + 1], np.sqrt(r1), X0[k + 1], U0[k + 1], XD0[k + 1], S[k + 1],
                   Sdot[k + 1], K[k + 1], ulo, uhi)
    cap = r1 - h * vd1 if vd1 > 0 else growth * r1
    cap = min(cap, growth * r1)
    if not cap > 0:
        return 0.0
    order = np.arange(unit.shape[1])
    u, x0, u0, xd0, Sk, Sd, Kk = unit[k], X0[k], U0[k], XD0[k], S[k], Sdot[k], K[k]
    if vdot_below(p, u, np.sqrt(cap), x0, u0, xd0, Sk, Sd, Kk, ulo, uhi, (r1 - cap) / h, order):
        return cap
    lo, hi = 0.0, cap
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if vdot_below(p, u, np.sqrt(mid), x0, u0, xd0, Sk, Sd, Kk, ulo, uhi, (r1 - mid) / h, order):
            lo = mid
        else:
            hi = mid
    return lo


def sampling_kernel(sys, sol, unit):
    """``interval(k, r1, h, growth, steps) -> rho_k``: one backward step of the sampling verifier
    on the grid solution ``sol`` with boundary points ``unit`` (G, k, n) at V = 1, compiled; None
    where numba is off or the system's f is not one derived from a model's definition."""
    mk = model_kernels(sys, "f")
    if mk is None:
        return None
    c = np.ascontiguousarray
    args = (c(unit, float), c(sol.x0, float), c(sol.u0, float), c(sol.xd0, float), c(sol.S, float),
            c(sol.Sdot, float), c(sol.K, float))
    p, run = sys.parameter_vector, mk.sampling_interval
    ulo, uhi = c(sys.u_min, float), c(sys.u_max, float)

    def interval(k, r1, h, growth, steps):
        return float(run(p, *args, int(k), float(r1), float(h), float(growth), int(steps), ulo, uhi))

    return interval
