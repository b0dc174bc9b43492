"""The tracking law's implementation, compiled: the look-up of one state (:func:`lookup_one`) and
the law of one loop at one sample (:func:`law`: the clock's restart at an expected impact,
hand-overs, the feed-forward lead, the input), which every compiled path runs: the single-loop
controller (:func:`control_one`, lqrtree.policy.TreeController), the batched call (:func:`batch_law`)
and the walker's rollouts (lqrtree.kernels.rollout.walker_rollout).  The numpy
:class:`lqrtree.closedloop.tracking.Tracker` is its oracle (the tests hold these to its arithmetic)
and the law where numba is off."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..systems.base import System
from . import core
from .core import jit


# A look-up of one state touches every flat row (tens of thousands on a dense tree) and a control
# call a handful of numbers: numpy's whole-array temporaries and its per-call overhead are most of
# both.  The kernels below do each in one pass, in the arithmetic of the numpy code they stand for.

@jit(inline="always")
def floor_wrap(di):
    """System.wrap of one coordinate (bit for bit: within (-3, 3) its floor is 0, so it is di)."""
    if -3.0 < di < 3.0:
        return di
    return di - 2 * np.pi * np.floor((di + np.pi) / (2 * np.pi))


@jit()
def lookup_one(x, x0, hw, S, rho, tgo, allowed, out_allowed, wrap, by_cost):
    """Tracker.lookup_rows of one state: among the rows whose funnel slice holds x (Tree.containing:
    the bounding box, then V <= rho) and are allowed, the least time to go (ties: 1e-3 V / rho) or
    the least V (``by_cost``); where none holds it, the full scan's choice (holding by V / rho <= 1,
    else the least V / rho among ``out_allowed``).  First minimum on ties, as np.argmin."""
    R, n = x0.shape
    d = np.empty(n)
    best, best_key = -1, np.inf
    for r in range(R):
        inbox = True
        for i in range(n):
            di = x[i] - x0[r, i]
            if wrap[i]:
                di = floor_wrap(di)
            if not abs(di) <= hw[r, i]:
                inbox = False
                break
            d[i] = di
        if not inbox or not allowed[r]:
            continue
        v = 0.0
        for i in range(n):
            for j in range(n):
                v += d[i] * S[r, i, j] * d[j]
        if v <= rho[r]:
            key = v if by_cost else tgo[r] + 1e-3 * v / rho[r]
            if best < 0 or key < best_key:
                best, best_key = r, key
    if best >= 0:
        return best
    best_in, key_in, best_out, ratio_out = -1, np.inf, -1, np.inf
    for r in range(R):
        if not allowed[r]:
            continue
        for i in range(n):
            di = x[i] - x0[r, i]
            d[i] = floor_wrap(di) if wrap[i] else di
        v = 0.0
        for i in range(n):
            for j in range(n):
                v += d[i] * S[r, i, j] * d[j]
        ratio = v / rho[r]
        if ratio <= 1.0:
            key = v if by_cost else tgo[r] + 1e-3 * ratio
            if best_in < 0 or key < key_in:
                best_in, key_in = r, key
        if best_out < 0:
            best_out = r                 # np.argmin of all-inf: the first row
        if out_allowed[r] and ratio < ratio_out:
            best_out, ratio_out = r, ratio
    return best_in if best_in >= 0 else best_out


class TrackingArrays(NamedTuple):
    """What the compiled tracking law reads of a chain, per piece ``pint`` (first row, rows, next
    piece, hands over on no clock, stays) and ``pflt`` (t0, tf, grid step, entry time on the next
    piece), per row ``rows`` (x0, xd0, u0, K, S, rho flattened: one array per kind of datum, since a
    compiled call's arguments cost ~65 ns each to pass), and ``sysv`` (u_min, u_max, wrap mask)."""

    pint: np.ndarray
    pflt: np.ndarray
    rows: np.ndarray
    sysv: np.ndarray

    @classmethod
    def of(cls, tr) -> "TrackingArrays":
        """The arrays of a tracker ``tr`` (:class:`lqrtree.closedloop.tracking.Tracker`)."""
        c, fl, sys = np.ascontiguousarray, tr.fl, tr.sys
        pint = c(np.stack([fl.offsets[:-1], tr.G, tr.next_piece, tr.stationary | tr.impact, tr.stay],
                          axis=1).astype(np.int64))
        pflt = c(np.stack([tr.t0, tr.tf, tr.h, tr.next_t], axis=1).astype(float))
        R = len(fl.rho)
        rows = c(np.concatenate([fl.x0, fl.xd0, fl.u0, fl.K.reshape(R, -1), fl.form.reshape(R, -1),
                                 fl.rho[:, None]], axis=1), float)
        sysv = np.concatenate([sys.u_min, sys.u_max, sys.wrap_mask]).astype(float)
        return cls(pint, pflt, rows, sysv)


@jit(inline="always")
def grid(p, tau, pint, pflt):
    """Tracker.rows_at of one loop: the rows (i0, i1) around clock tau on piece p and the weight
    between them, clamped to the piece's grid."""
    G = pint[p, 1]
    g = (tau - pflt[p, 0]) / pflt[p, 2]
    g0 = min(max(int(np.floor(g)), 0), max(G - 2, 0))
    a = min(max(g - g0, 0.0), 1.0)
    if G <= 1:
        a = 0.0
    i0 = pint[p, 0] + g0
    i1 = min(i0 + 1, pint[p, 0] + G - 1)
    return i0, i1, a


@jit(inline="always")
def deviation(x, p, tau, pint, pflt, rows, sysv, d):
    """Tracker.nominal of one loop and the wrapped deviation from it: the rows (i0, i1) around
    clock tau on piece p, the weight a between them, and into d wrap(x - x0), the nominal cubic
    Hermite between the rows and extended along its end velocity beyond the piece's ends."""
    n = x.shape[0]
    m = (sysv.shape[0] - n) // 2
    i0, i1, a = grid(p, tau, pint, pflt)
    hp = pflt[p, 2]
    beyond = tau - min(max(tau, pflt[p, 0]), pflt[p, 1])
    end = i1 if beyond > 0 else i0
    h00, h10 = 2 * a**3 - 3 * a**2 + 1, a**3 - 2 * a**2 + a
    h01, h11 = -2 * a**3 + 3 * a**2, a**3 - a**2
    for k in range(n):
        xk = (h00 * rows[i0, k] + h10 * hp * rows[i0, n + k] + h01 * rows[i1, k] + h11 * hp * rows[i1, n + k]
              + beyond * rows[end, n + k])
        dk = x[k] - xk
        if sysv[2 * m + k] != 0.0:
            dk = floor_wrap(dk)
        d[k] = dk
    return i0, i1, a


@jit(inline="always")
def law(t, x, p, offset, t_imp, hand_over, limit, lead, pint, pflt, rows, sysv, d, u):
    """The tracking law of one loop at one sample (Tracker.__call__ once impacts are seen and
    loops entered, in its arithmetic), into u: an expected impact that happened at ``t_imp`` (NaN:
    none) restarts the clock at the post-impact piece's start (Tracker._resync); hand-overs at
    the ends of pieces (if ``hand_over``; up to 8); u = sat(u0 - K d), K linear between the rows
    and u0 fed forward ``lead`` seconds.  Returns (p, offset, outside): the loop's piece and clock
    after them, and whether V = d' S d > limit * rho there."""
    n, m = x.shape[0], u.shape[0]
    cu, cK = 2 * n, 2 * n + m
    cS = cK + m * n
    cr = cS + n * n
    if t_imp == t_imp:
        p = pint[p, 2]
        offset = pflt[p, 0] - t_imp
    for _ in range(8 if hand_over else 0):
        tau = t + offset
        if pint[p, 3] or not tau > pflt[p, 1]:
            break
        offset = pflt[p, 3] + (tau - pflt[p, 1]) - t
        p = pint[p, 2]
    tau = t + offset
    i0, i1, a = deviation(x, p, tau, pint, pflt, rows, sysv, d)
    V = 0.0
    for i in range(n):
        for j in range(n):
            V += d[i] * rows[i0, cS + i * n + j] * d[j]
    outside = V > limit * ((1 - a) * rows[i0, cr] + a * rows[i1, cr])
    j0, j1, b = grid(p, tau + lead, pint, pflt)
    for i in range(m):
        Kd = 0.0
        for j in range(n):
            c = cK + i * n + j
            Kd += ((1 - a) * rows[i0, c] + a * rows[i1, c]) * d[j]
        ui = (1 - b) * rows[j0, cu + i] + b * rows[j1, cu + i] - Kd
        if ui < sysv[i]:                     # (np.clip's: NaN stays NaN)
            ui = sysv[i]
        elif ui > sysv[m + i]:
            ui = sysv[m + i]
        u[i] = ui
    return p, offset, outside


@jit()
def control_one(t, x, p, offset, t_imp, limit, lead, pint, pflt, rows, sysv, u):
    """:func:`law` of the single-loop controller (lqrtree.policy.TreeController): (p, offset,
    outside) and the input into u."""
    d = np.empty(x.shape[0])
    return law(t, x, p, offset, t_imp, True, limit, lead, pint, pflt, rows, sysv, d, u)


@jit()
def batch_law(t, X, piece, offset, t_imp, lead, hand_over, limit, pint, pflt, rows, sysv, outside):
    """:func:`law` of each of B loops (Tracker.__call__ once impacts are seen and loops entered),
    loop b's impact at ``t_imp[b]`` (NaN: none) and its lead ``lead[b]``: ``piece`` and ``offset``
    updated in place, ``outside[b]`` set; returns u (B, m)."""
    B, n = X.shape
    m = (sysv.shape[0] - n) // 2
    u = np.empty((B, m))
    d = np.empty(n)
    for b in range(B):
        piece[b], offset[b], outside[b] = law(t[b], X[b], piece[b], offset[b], t_imp[b], hand_over, limit,
                                              lead[b], pint, pflt, rows, sysv, d, u[b])
    return u


def lookup_arrays(tr) -> tuple:
    """The arguments of :func:`lookup_one` after the state, for the tracker ``tr``'s chain."""
    c, fl = np.ascontiguousarray, tr.fl
    return (c(fl.x0, float), c(fl.hw, float), c(fl.form, float), c(fl.rho, float), c(fl.tgo, float),
            c(np.broadcast_to(tr.allowed, fl.rho.shape), bool), c(np.broadcast_to(tr.allowed, fl.rho.shape), bool),
            c(tr.sys.wrap_mask, bool), bool(tr.by_cost))


def lookup_kernel(tr):
    """``row(x) -> int``: :meth:`lqrtree.closedloop.tracking.Tracker.lookup_rows` of one state x on
    the chain of the tracker ``tr``, compiled; None where numba is off or the system wraps its
    states its own way."""
    if not core.available() or type(tr.sys).wrap is not System.wrap:
        return None
    c = np.ascontiguousarray
    args = lookup_arrays(tr)

    def row(x):
        return int(lookup_one(c(x, float), *args))

    return row

