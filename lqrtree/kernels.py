"""Compiled (numba) kernels: the rollouts' innermost loop, one RK4 step of the compass gait or
the cart-pole; the single-loop policy (:class:`lqrtree.policy.TreeController`), its look-up of one
state and its per-call tracking, and the batch policy of trees without impacts; and the
Hermite-Simpson defects of a collocation segment with their Jacobian (``trajopt._segment_defects``:
any system, its f and A, B evaluated by numpy, the arithmetic around them here, ~25 small numpy
operations per evaluation otherwise).

``simulation._rk4`` is the call under every rollout: the closed loop's step and, for a walker,
each trial of the strike search and the rest of a step after an impact.  With numpy each of its
four f calls is a dozen whole-array operations; for the few states of a strike search, a
verifier's rollout or a single loop, numpy's per-call overhead is nearly all of it.  The kernel does one state at a time
in the same arithmetic, in the same order, as the system's ``f`` and ``_rk4`` (measured: the same
numbers to the last bit on the gait's rollouts; ``tests/test_kernels.py`` holds them to 1e-12).

numba is a dependency (pyproject.toml); where it cannot be imported, or ``LQRTREE_NUMBA=0``, or
the system is neither the compass gait nor the cart-pole with its own ``f``, ``rk4_kernel`` returns
None and the numpy path runs (the policy's kernels likewise: ``tests/test_policy.py`` holds them to
the numpy rows and inputs).  Compiled once per machine (``cache=True``, numba's cache beside
this file), so build workers do not each pay the compilation.
"""
from __future__ import annotations

import os

import numpy as np

from .systems.base import System
from .systems.cart_pole import CartPole
from .systems.compass_gait import CompassGait

try:                                              # pragma: no cover - depends on the install
    if os.environ.get("LQRTREE_NUMBA", "1") == "0":
        raise ImportError("LQRTREE_NUMBA=0")
    import numba
except ImportError:                               # pragma: no cover
    numba = None


def available() -> bool:
    return numba is not None


def _jit(**kw):
    """numba.njit(**kw), or the plain function where numba is missing (never called then)."""
    return (lambda fn: fn) if numba is None else numba.njit(cache=True, **kw)


#: which dynamics a kernel runs
_COMPASS_GAIT, _CART_POLE = 0, 1


@_jit(inline="always")
def _f(kind, p, y0, y1, y2, y3, tau, out):
    """The system's f of one state y, in its arithmetic and order: the compass gait's with
    p = (m, m_h, a, b, l, g), the cart-pole's with p = (m_c, m_p, l, g)."""
    if kind == _COMPASS_GAIT:
        q1, q2, v1, v2 = y0, y1, y2, y3
        m, mh, a, b, l, g = p[0], p[1], p[2], p[3], p[4], p[5]
        s, c = np.sin(q2 - q1), np.cos(q2 - q1)
        I1, I2, K = m * b * b, mh * l * l + m * (l * l + a * a), mh * l + m * (a + l)
        mlb = m * l * b
        M12 = -mlb * c
        D = I1 * I2 - M12 * M12
        r1 = tau - mlb * v2 * v2 * s - m * b * g * np.sin(q1)
        r2 = -tau + mlb * v1 * v1 * s + K * g * np.sin(q2)
        out[0] = v1
        out[1] = v2
        out[2] = (I2 * r1 - M12 * r2) / D
        out[3] = (-M12 * r1 + I1 * r2) / D
    else:
        th, xd, thd = y1, y2, y3
        mc, mp, l, g = p[0], p[1], p[2], p[3]
        s, c = np.sin(th), np.cos(th)
        D = mc + mp * s * s
        out[0] = xd
        out[1] = thd
        out[2] = (tau + mp * s * (l * thd * thd + g * c)) / D
        out[3] = (-tau * c - mp * l * thd * thd * c * s - (mc + mp) * g * s) / (l * D)


@_jit()
def _rk4(kind, p, X, U, H):
    """simulation._rk4 of a 4-state system: row i steps by H[i] with the input U[i] held."""
    n = X.shape[0]
    Y = np.empty_like(X)
    k1, k2, k3, k4, y = np.empty(4), np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    for i in range(n):
        h = H[i]
        tau = U[i, 0]
        _f(kind, p, X[i, 0], X[i, 1], X[i, 2], X[i, 3], tau, k1)
        for j in range(4):
            y[j] = X[i, j] + 0.5 * h * k1[j]
        _f(kind, p, y[0], y[1], y[2], y[3], tau, k2)
        for j in range(4):
            y[j] = X[i, j] + 0.5 * h * k2[j]
        _f(kind, p, y[0], y[1], y[2], y[3], tau, k3)
        for j in range(4):
            y[j] = X[i, j] + h * k3[j]
        _f(kind, p, y[0], y[1], y[2], y[3], tau, k4)
        for j in range(4):
            Y[i, j] = X[i, j] + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j])
    return Y


def rk4_kernel(sys):
    """``step(x (B, n), u (B, m), h scalar or (B,)) -> x_next`` compiled for ``sys``, or None."""
    if numba is None:
        return None
    dyn = _dynamics(sys)
    if dyn is None:
        return None
    kind, p = dyn

    def step(x, u, h):
        x = np.ascontiguousarray(x, dtype=float)
        H = np.full(len(x), h, dtype=float) if np.ndim(h) == 0 else np.ascontiguousarray(h, dtype=float)
        return _rk4(kind, p, x, np.ascontiguousarray(u, dtype=float), H)

    return step


# ---- the tree policy's single loop (lqrtree.policy) ---------------------------------------------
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
    n = x.shape[0]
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
    return p, offset, i0, i1, a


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
    if numba is None or type(sys).wrap is not System.wrap:
        return None
    c = np.ascontiguousarray
    args = (c(fl.x0, float), c(fl.hw, float), c(fl.S, float), c(fl.rho, float), c(fl.tgo, float),
            c(np.broadcast_to(allowed, fl.rho.shape), bool), c(np.broadcast_to(out_allowed, fl.rho.shape), bool),
            c(sys.wrap_mask, bool), bool(by_cost))

    def row(x):
        return int(_lookup_one(c(x, float), *args))

    return row


def control_kernel(sys, fl, pieces: dict):
    """``step(t, x, p, offset, check, margin, ff, lead, u) -> (p, offset, status)``: the single loop's
    tracking call (:func:`_control`) over the flat rows ``fl`` and the per-piece arrays
    ``pieces`` (offsets, G, next_piece, held, stay, t0, tf, h, next_t), compiled; None where numba
    is off."""
    if numba is None:
        return None
    c = np.ascontiguousarray
    pint = c(np.stack([pieces["offsets"], pieces["G"], pieces["next_piece"], pieces["held"], pieces["stay"]],
                      axis=1).astype(np.int64))
    pflt = c(np.stack([pieces["t0"], pieces["tf"], pieces["h"], pieces["next_t"]], axis=1).astype(float))
    R = len(fl.rho)
    # one array per kind of datum: a compiled call's arguments cost ~65 ns each to pass
    rows = c(np.concatenate([fl.x0, fl.xd0, fl.u0, fl.K.reshape(R, -1), fl.S.reshape(R, -1), fl.rho[:, None]],
                            axis=1), float)
    sysv = np.concatenate([sys.u_min, sys.u_max, sys.wrap_mask]).astype(float)

    def step(t, x, p, offset, check, margin, ff, lead, u):
        return _control(t, x, p, offset, check, margin, ff, lead, pint, pflt, rows, sysv, u)

    return step


@_jit()
def hermite_simpson_midpoints(X, U, F, h):
    """Midpoints of a collocation segment: x_c, u_c (N-1, .) from the knots' X, U and F = f(X, U)."""
    N, n = X.shape
    m = U.shape[1]
    xc, uc = np.empty((N - 1, n)), np.empty((N - 1, m))
    for k in range(N - 1):
        for i in range(n):
            xc[k, i] = 0.5 * (X[k, i] + X[k + 1, i]) + (h / 8) * (F[k, i] - F[k + 1, i])
        for i in range(m):
            uc[k, i] = 0.5 * (U[k, i] + U[k + 1, i])
    return xc, uc


@_jit()
def hermite_simpson_defects(X, F, A, B, Fc, Ac, Bc, h, T, d, J):
    """trajopt._segment_defects' defects d (N-1, n) and Jacobian blocks J (N-1, n, 2n + 2m + 1),
    written in place, in its arithmetic (see there for the formulas)."""
    N, n = X.shape
    m = B.shape[2]
    c = 1.0 / (12 * (N - 1))
    for k in range(N - 1):
        for i in range(n):
            dx = X[k, i] - X[k + 1, i]
            d[k, i] = dx / h + (F[k, i] + F[k + 1, i] + 4.0 * Fc[k, i]) / 6
            t = 0.0
            for j in range(n):
                t += Ac[k, i, j] * (F[k, j] - F[k + 1, j])
            J[k, i, 2 * n + 2 * m] = t * c - dx / (h * T)
            for j in range(n):
                s0, s1 = 0.0, 0.0
                for l in range(n):
                    s0 += Ac[k, i, l] * A[k, l, j]
                    s1 += Ac[k, i, l] * A[k + 1, l, j]
                e = 1.0 / h if i == j else 0.0
                J[k, i, j] = s0 * (h / 12) + A[k, i, j] / 6 + e + Ac[k, i, j] / 3
                J[k, i, n + j] = -s1 * (h / 12) + A[k + 1, i, j] / 6 - e + Ac[k, i, j] / 3
            for j in range(m):
                s0, s1 = 0.0, 0.0
                for l in range(n):
                    s0 += Ac[k, i, l] * B[k, l, j]
                    s1 += Ac[k, i, l] * B[k + 1, l, j]
                J[k, i, 2 * n + j] = s0 * (h / 12) + B[k, i, j] / 6 + Bc[k, i, j] / 3
                J[k, i, 2 * n + m + j] = -s1 * (h / 12) + B[k + 1, i, j] / 6 + Bc[k, i, j] / 3


@_jit()
def _riccati_rhs(P, A, BRB, Q):
    """dS/dt = -(Q - S B R^-1 B' S + S A + A' S), with BRB = B R^-1 B'."""
    SA = P @ A
    return -(Q - P @ BRB @ P + SA + SA.T)


@_jit()
def riccati_sweep(A, BRB, Q, S, k, h, inner, stiff):
    """tvlqr_segment's backward sweep: S[k] from S[k+1] for k = k, k-1, ..., 0 by ``inner`` RK4 steps
    of h / inner per grid step, A and BRB = B R^-1 B' given at the 2 * inner + 1 points of each grid
    step (each inner step's ends and middle; grid row k is point 2 * inner * k).  Stops before the
    first grid step whose inner step passes ``stiff`` (h / inner * 2 |A - BRB S|_2 at its later
    end, RK4's real-axis stability) and returns its index, the caller cutting it finer; -1 when
    done.  Plain numpy where numba is missing."""
    F = 2 * inner
    hs = h / inner
    while k >= 0:
        P = S[k + 1].copy()
        j = (k + 1) * F
        if hs * 2.0 * np.linalg.norm(A[j] - BRB[j] @ P, 2) > stiff:
            return k
        for i in range(inner):
            j0 = j - 2 * i
            k1 = _riccati_rhs(P, A[j0], BRB[j0], Q)
            k2 = _riccati_rhs(P - 0.5 * hs * k1, A[j0 - 1], BRB[j0 - 1], Q)
            k3 = _riccati_rhs(P - 0.5 * hs * k2, A[j0 - 1], BRB[j0 - 1], Q)
            k4 = _riccati_rhs(P - hs * k3, A[j0 - 2], BRB[j0 - 2], Q)
            P = P - hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            P = 0.5 * (P + P.T)
        S[k] = P
        k -= 1
    return -1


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


# ---- the sampling verifier's level search (lqrtree.verification.sampling_rho) ----------------
# One grid interval's bisection evaluates V̇ at a few hundred boundary points some 30 times; with
# numpy each evaluation is a dozen whole-array operations on (k, 4) arrays, and their per-call
# overhead was most of a walker build's time (~80 % of it in verification, measured by cProfile).

@_jit(inline="always")
def _vdot_one(kind, p, z, s, x0, u0, xd0, S, Sdot, K, ulo, uhi, xb, xdot):
    """V̇ at xbar = s z (funnel.closed_loop_vdot of one state, one input):
    2 xbar' S (f(x0 + xbar, sat(u0 - K xbar)) - xd0) + xbar' Sdot xbar."""
    tau = u0[0]
    for j in range(4):
        xb[j] = s * z[j]
        tau -= K[0, j] * xb[j]
    tau = min(max(tau, ulo), uhi)
    _f(kind, p, x0[0] + xb[0], x0[1] + xb[1], x0[2] + xb[2], x0[3] + xb[3], tau, xdot)
    v = 0.0
    for a in range(4):
        sa, da = 0.0, 0.0
        for b in range(4):
            sa += S[a, b] * (xdot[b] - xd0[b])
            da += Sdot[a, b] * xb[b]
        v += xb[a] * (2.0 * sa + da)
    return v


@_jit()
def _max_vdot(kind, p, unit, s, x0, u0, xd0, S, Sdot, K, ulo, uhi):
    """max of V̇ over the points s z, z the rows of ``unit``; +inf if any is NaN."""
    best = -np.inf
    xb, xdot = np.empty(4), np.empty(4)
    for i in range(unit.shape[0]):
        v = _vdot_one(kind, p, unit[i], s, x0, u0, xd0, S, Sdot, K, ulo, uhi, xb, xdot)
        if v != v:
            return np.inf
        best = max(best, v)
    return best


@_jit()
def _vdot_below(kind, p, unit, s, x0, u0, xd0, S, Sdot, K, ulo, uhi, thr, order):
    """Whether V̇ <= thr at every point s z (NaN fails), as ``_max_vdot(...) <= thr``; looks at the
    point that failed last first (``order[0]``, moved there on a failure) and stops at a failure."""
    xb, xdot = np.empty(4), np.empty(4)
    for r in range(unit.shape[0]):
        i = order[r]
        v = _vdot_one(kind, p, unit[i], s, x0, u0, xd0, S, Sdot, K, ulo, uhi, xb, xdot)
        if not v <= thr:
            order[r] = order[0]
            order[0] = i
            return False
    return True


@_jit()
def _sampling_interval(kind, p, unit, X0, U0, XD0, S, Sdot, K, k, r1, h, growth, steps, ulo, uhi):
    """rho at grid time k given rho(t_k+1) = r1 (verification.sampling_rho's step, same rule)."""
    vd1 = _max_vdot(kind, p, unit[k + 1], np.sqrt(r1), X0[k + 1], U0[k + 1], XD0[k + 1], S[k + 1],
                    Sdot[k + 1], K[k + 1], ulo, uhi)
    cap = r1 - h * vd1 if vd1 > 0 else growth * r1
    cap = min(cap, growth * r1)
    if not cap > 0:
        return 0.0
    order = np.arange(unit.shape[1])
    u, x0, u0, xd0, Sk, Sd, Kk = unit[k], X0[k], U0[k], XD0[k], S[k], Sdot[k], K[k]
    if _vdot_below(kind, p, u, np.sqrt(cap), x0, u0, xd0, Sk, Sd, Kk, ulo, uhi, (r1 - cap) / h, order):
        return cap
    lo, hi = 0.0, cap
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if _vdot_below(kind, p, u, np.sqrt(mid), x0, u0, xd0, Sk, Sd, Kk, ulo, uhi, (r1 - mid) / h, order):
            lo = mid
        else:
            hi = mid
    return lo


def _dynamics(sys):
    """(kind, parameters) of a system whose own f the kernels compile, else None."""
    if isinstance(sys, CompassGait) and type(sys).f is CompassGait.f:
        return _COMPASS_GAIT, np.array((sys.mass_leg, sys.mass_hip, sys.a, sys.b, sys.l, sys.gravity))
    if isinstance(sys, CartPole) and type(sys).f is CartPole.f:
        return _CART_POLE, np.array((sys.mass_cart, sys.mass_pole, sys.length, sys.gravity))
    return None


def sampling_kernel(sys, sol, unit):
    """``interval(k, r1, h, growth, steps) -> rho_k``: one backward step of the sampling verifier
    on the grid solution ``sol`` with boundary points ``unit`` (G, k, n) at V = 1, compiled; None
    where numba is off or the system's f is not one the kernels have."""
    dyn = _dynamics(sys) if numba is not None else None
    if dyn is None or sys.m != 1:
        return None
    kind, p = dyn
    c = np.ascontiguousarray
    args = (c(unit, float), c(sol.x0, float), c(sol.u0, float), c(sol.xd0, float), c(sol.S, float),
            c(sol.Sdot, float), c(sol.K, float))
    ulo, uhi = float(sys.u_min[0]), float(sys.u_max[0])

    def interval(k, r1, h, growth, steps):
        return float(_sampling_interval(kind, p, *args, int(k), float(r1), float(h), float(growth),
                                        int(steps), ulo, uhi))

    return interval
