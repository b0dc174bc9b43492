"""The tree policy's compiled paths: the single loop (lqrtree.policy.TreeController), its look-up
of one state and its per-call tracking, and the batch policy of trees without impacts."""
from __future__ import annotations

import numpy as np

from ..systems.base import System
from . import core
from .core import _jit


# A look-up of one state touches every flat row (tens of thousands on a dense tree) and a control
# call a handful of numbers: numpy's whole-array temporaries and its per-call overhead are most of
# both.  The kernels below do each in one pass, in the arithmetic of the numpy code they stand for.

@_jit(inline="always")
def _floor_wrap(di):
    """System.wrap of one coordinate (bit for bit: within (-3, 3) its floor is 0, so it is di)."""
    if -3.0 < di < 3.0:
        return di
    return di - 2 * np.pi * np.floor((di + np.pi) / (2 * np.pi))


@_jit()
def _lookup_one(x, x0, hw, S, rho, tgo, allowed, out_allowed, wrap, by_cost):
    """BatchPolicy.lookup_rows of one state: among the rows whose funnel slice holds x (Tree.containing:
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
                di = _floor_wrap(di)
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
            d[i] = _floor_wrap(di) if wrap[i] else di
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


@_jit(inline="always")
def _grid(p, tau, pint, pflt):
    """TreeController._grid: rows (i0, i1) around clock tau on piece p and the weight between."""
    G = pint[p, 1]
    if G > 1:
        g = (tau - pflt[p, 0]) / pflt[p, 2]
        g0 = min(max(int(g), 0), G - 2)
        a = min(max(g - g0, 0.0), 1.0)
    else:
        g0, a = 0, 0.0
    i0 = pint[p, 0] + g0
    return i0, (i0 + 1 if G > 1 else i0), a


@_jit(inline="always")
def _track_rows(t, x, p, offset, pint, pflt, rows, sysv, d):
    """TreeController._rows: hand over at the ends of pieces, then the rows around the clock and
    the wrapped deviation d from the (Hermite-interpolated, end-extended) nominal."""
    tau = t + offset
    if not pint[p, 3]:
        for _ in range(8):
            if tau <= pflt[p, 1]:
                break
            offset = pflt[p, 3] + (tau - pflt[p, 1]) - t
            p = pint[p, 2]
            tau = t + offset
            if pint[p, 3]:
                break
    i0, i1, a = _deviation(x, p, tau, pint, pflt, rows, sysv, d)
    return p, offset, i0, i1, a


@_jit(inline="always")
def _deviation(x, p, tau, pint, pflt, rows, sysv, d):
    """The rows (i0, i1) around clock tau on piece p, the weight a between them, and into d the
    wrapped deviation of x from the (Hermite-interpolated, end-extended) nominal there."""
    n = x.shape[0]
    i0, i1, a = _grid(p, tau, pint, pflt)
    G, hp = pint[p, 1], pflt[p, 2]
    a2, a3 = a * a, a * a * a
    m = (sysv.shape[0] - n) // 2
    for k in range(n):
        if G > 1:
            c = ((2 * a3 - 3 * a2 + 1) * rows[i0, k] + (a3 - 2 * a2 + a) * hp * rows[i0, n + k]
                 + (-2 * a3 + 3 * a2) * rows[i1, k] + (a3 - a2) * hp * rows[i1, n + k])
        else:
            c = rows[i0, k]
        if tau > pflt[p, 1]:
            c = c + (tau - pflt[p, 1]) * rows[i1, n + k]
        elif tau < pflt[p, 0]:
            c = c + (tau - pflt[p, 0]) * rows[i0, n + k]
        dk = x[k] - c
        if sysv[2 * m + k] != 0.0:
            dk = (dk + np.pi) % (2 * np.pi) - np.pi
        d[k] = dk
    return i0, i1, a


@_jit()
def _control(t, x, p, offset, check, margin, ff, lead, pint, pflt, rows, sysv, u):
    """TreeController.__call__ from its piece p and clock offset, past the hybrid checks: the input
    into u and (p, offset, look) after the hand-overs, look = 1 when ``check`` (a look-up is allowed
    now) and the loop is off its piece's funnel by the margin (V > (1 + margin) rho there, not a
    piece it stays on), else 0.  ``ff``: feed forward the nominal input ``lead`` seconds ahead.  Per piece, ``pint`` holds (first row, rows, next piece, hands over on no clock, stays)
    and ``pflt`` (t0, tf, grid step, entry time on the next piece); per row, ``rows`` holds
    (x0, xd0, u0, K, S, rho) flattened; ``sysv`` is (u_min, u_max, wrap mask)."""
    n, m = x.shape[0], u.shape[0]
    cu, cK = 2 * n, 2 * n + m
    cS = cK + m * n
    cr = cS + n * n
    d = np.empty(n)
    p, offset, i0, i1, a = _track_rows(t, x, p, offset, pint, pflt, rows, sysv, d)
    look = 0
    if check and not pint[p, 4]:
        lev = rows[i0, cr] + a * (rows[i1, cr] - rows[i0, cr])
        v = 0.0
        for j in range(n):
            w = 0.0
            for i in range(n):
                w += d[i] * rows[i0, cS + i * n + j]
            v += w * d[j]
        if v > (1.0 + margin) * lev:
            look = 1
    j0, j1, b = i0, i1, a
    if ff:
        j0, j1, b = _grid(p, t + offset + lead, pint, pflt)
    for i in range(m):
        Kd = 0.0
        for j in range(n):
            c = cK + i * n + j
            Kd += (rows[i0, c] + a * (rows[i1, c] - rows[i0, c])) * d[j]
        ui = rows[j0, cu + i] + b * (rows[j1, cu + i] - rows[j0, cu + i]) - Kd
        u[i] = min(max(ui, sysv[i]), sysv[m + i])
    return p, offset, look


def lookup_kernel(sys, fl, allowed: np.ndarray, out_allowed: np.ndarray, by_cost: bool):
    """``row(x) -> int``: :meth:`lqrtree.policy.BatchPolicy.lookup_rows` of one state x over the
    flat rows ``fl`` (a :class:`lqrtree.tree.FlatTree`), compiled; None where numba is off or the
    system wraps its states its own way."""
    if not core.available() or type(sys).wrap is not System.wrap:
        return None
    c = np.ascontiguousarray
    args = (c(fl.x0, float), c(fl.hw, float), c(fl.S, float), c(fl.rho, float), c(fl.tgo, float),
            c(np.broadcast_to(allowed, fl.rho.shape), bool), c(np.broadcast_to(out_allowed, fl.rho.shape), bool),
            c(sys.wrap_mask, bool), bool(by_cost))

    def row(x):
        return int(_lookup_one(c(x, float), *args))

    return row


def tracking_arrays(sys, fl, pieces: dict):
    """The arguments of :func:`_control` that do not change between calls: per piece ``pint``
    (first row, rows, next piece, hands over on no clock, stays) and ``pflt`` (t0, tf, grid step,
    entry time on the next piece), per row ``rows`` (x0, xd0, u0, K, S, rho flattened), and
    ``sysv`` (u_min, u_max, wrap mask)."""
    c = np.ascontiguousarray
    pint = c(np.stack([pieces["offsets"], pieces["G"], pieces["next_piece"], pieces["held"], pieces["stay"]],
                      axis=1).astype(np.int64))
    pflt = c(np.stack([pieces["t0"], pieces["tf"], pieces["h"], pieces["next_t"]], axis=1).astype(float))
    R = len(fl.rho)
    # one array per kind of datum: a compiled call's arguments cost ~65 ns each to pass
    rows = c(np.concatenate([fl.x0, fl.xd0, fl.u0, fl.K.reshape(R, -1), fl.S.reshape(R, -1), fl.rho[:, None]],
                            axis=1), float)
    sysv = np.concatenate([sys.u_min, sys.u_max, sys.wrap_mask]).astype(float)
    return pint, pflt, rows, sysv


def control_kernel(sys, fl, pieces: dict):
    """``step(t, x, p, offset, check, margin, ff, lead, u) -> (p, offset, status)``: the single loop's
    tracking call (:func:`_control`) over the flat rows ``fl`` and the per-piece arrays
    ``pieces`` (offsets, G, next_piece, held, stay, t0, tf, h, next_t), compiled; None where numba
    is off."""
    if not core.available():
        return None
    pint, pflt, rows, sysv = tracking_arrays(sys, fl, pieces)

    def step(t, x, p, offset, check, margin, ff, lead, u):
        return _control(t, x, p, offset, check, margin, ff, lead, pint, pflt, rows, sysv, u)

    return step


@_jit()
def fixed_point_policy(t, X, piece, offset, hand_over, t0, tf, G, h, offsets, next_piece, next_t,
                       hands_over, x0, xd0, S, rho, K, u0, wrap, u_min, u_max, limit, outside):
    """policy.BatchPolicy.__call__ of a tree without impacts, loop by loop in its arithmetic: hand
    over at the end of a piece (if ``hand_over``; up to 8 times; ``hands_over``: per piece, not
    stationary), the nominal by
    cubic Hermite interpolation between the piece's grid rows (extended along the end velocity
    beyond its ends), d = wrap(x - x0), u = clip(u0 - K d) with u0, K linear between the rows.
    ``piece`` and ``offset`` are updated in place; ``outside[b]``: d'S d > limit * rho there.
    Returns u (B, m)."""
    B, n = X.shape
    m = u0.shape[1]
    u = np.empty((B, m))
    d = np.empty(n)
    two_pi = 2 * np.pi
    for b in range(B):
        for _ in range(8 if hand_over else 0):
            p = piece[b]
            tau = t[b] + offset[b]
            if not (hands_over[p] and tau > tf[p]):
                break
            offset[b] = next_t[p] + (tau - tf[p]) - t[b]
            piece[b] = next_piece[p]
        p = piece[b]
        tau = t[b] + offset[b]
        g = (tau - t0[p]) / h[p]
        g0 = min(max(int(np.floor(g)), 0), max(G[p] - 2, 0))
        a = min(max(g - g0, 0.0), 1.0)
        if G[p] <= 1:
            a = 0.0
        i0 = offsets[p] + g0
        i1 = min(i0 + 1, offsets[p + 1] - 1)
        beyond = tau - min(max(tau, t0[p]), tf[p])
        end = i1 if beyond > 0 else i0
        hp = h[p]
        h00, h10 = 2 * a**3 - 3 * a**2 + 1, a**3 - 2 * a**2 + a
        h01, h11 = -2 * a**3 + 3 * a**2, a**3 - a**2
        for i in range(n):
            xi = (h00 * x0[i0, i] + h10 * hp * xd0[i0, i] + h01 * x0[i1, i] + h11 * hp * xd0[i1, i]
                  + beyond * xd0[end, i])
            di = X[b, i] - xi
            if wrap[i]:
                di -= two_pi * np.floor((di + np.pi) / two_pi)
            d[i] = di
        V = 0.0
        for i in range(n):
            for j in range(n):
                V += d[i] * S[i0, i, j] * d[j]
        outside[b] = V > limit * ((1 - a) * rho[i0] + a * rho[i1])
        for i in range(m):
            Kd = 0.0
            for j in range(n):
                Kd += ((1 - a) * K[i0, i, j] + a * K[i1, i, j]) * d[j]
            ui = (1 - a) * u0[i0, i] + a * u0[i1, i] - Kd
            if ui < u_min[i]:                   # (np.clip's: NaN stays NaN)
                ui = u_min[i]
            elif ui > u_max[i]:
                ui = u_max[i]
            u[b, i] = ui
    return u
