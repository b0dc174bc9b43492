"""numba itself (``available``, the ``_jit`` decorator that caches on disk), and the dynamics the
kernels compile: one state's f and the batch RK4 step of the compass gait and the cart-pole."""
from __future__ import annotations

import os

import numpy as np

from ..systems.cart_pole import CartPole
from ..systems.compass_gait import CompassGait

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
    if not available():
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


def _dynamics(sys):
    """(kind, parameters) of a system whose own f the kernels compile, else None."""
    if isinstance(sys, CompassGait) and type(sys).f is CompassGait.f:
        return _COMPASS_GAIT, np.array((sys.mass_leg, sys.mass_hip, sys.a, sys.b, sys.l, sys.gravity))
    if isinstance(sys, CartPole) and type(sys).f is CartPole.f:
        return _CART_POLE, np.array((sys.mass_cart, sys.mass_pole, sys.length, sys.gravity))
    return None
