"""The ``sos`` verifier's jump: a slice of the funnel through the reset map (a walker's heel
strike), or through another map's degree-2 Taylor polynomial (a cycle's return map)."""
from __future__ import annotations

import math

import numpy as np

from ...systems.base import System
from .sdp import Sdp, chain_cached, exponents, gram_map, gram_times_fixed, linear_poly, space, squared_norm, tensor_coeffs, times_fixed
from .taylor import whiten


def _reset_taylor(sys: System, x: np.ndarray, eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Delta(x), J, H): the reset map's value, exact Jacobian, and second derivatives
    H[i, j, k] = d2 Delta_i / dx_j dx_k by central differences of the exact Jacobian."""
    n = len(x)
    J = np.asarray(sys.reset_jacobian(x), float)
    E = eps * np.eye(n)
    Jp = np.asarray(sys.reset_jacobian(x[None] + E), float)      # (k, i, j)
    Jm = np.asarray(sys.reset_jacobian(x[None] - E), float)
    H = np.transpose((Jp - Jm) / (2 * eps), (1, 2, 0))
    return np.asarray(sys.reset(x), float), J, 0.5 * (H + np.swapaxes(H, 1, 2))


def sos_jump_bound(sys: System, x_minus: np.ndarray, S_minus: np.ndarray, rho_minus: float,
                   x_plus: np.ndarray, S_plus: np.ndarray, opt, taylor=None) -> float:
    """Certified upper bound on V+ = (Delta(x) - x_plus)' S_plus (Delta(x) - x_plus) over the states
    x on the guard with (x - x_minus)' S_minus (x - x_minus) <= rho_minus.

    ``taylor`` = (Delta(x_minus), J, H) replaces the reset map by another map's degree-2 Taylor
    polynomial (a cycle's return map: :func:`lqrtree.limit_cycle.return_map_taylor`).
    The reset map is its degree-2 Taylor polynomial about x_minus and the guard its linearisation
    (exact for the compass gait's guard, which is linear in the angles).  One SDP in v, with
    x = x_minus + sqrt(rho_minus) L^-T v (the slice is the unit ball v'v <= 1):
        minimise gamma  s.t.  gamma - V+(v) - sigma(v) (1 - v'v) - mu(v) g(v)  is SOS,
    sigma SOS (degree 2), mu free (degree 3).  Returns 0 when the slice does not meet the guard
    (no state of it strikes there) and inf when the program fails."""
    n = sys.n
    D = 4
    x_minus = np.asarray(x_minus, float)
    T = whiten(S_minus) * math.sqrt(rho_minus)          # z = T v
    gx = float(sys.guard(x_minus))
    a = np.asarray(sys.guard_gradient(x_minus), float) @ T
    na = float(np.linalg.norm(a))
    if na == 0 or abs(gx) > na:                           # the hyperplane misses the unit ball
        return 0.0
    d0, J, H = _reset_taylor(sys, x_minus) if taylor is None else (np.asarray(t, float) for t in taylor)
    e0 = d0 - np.asarray(x_plus, float)
    JT = J @ T
    HT = np.einsum("ijk,ja,kb->iab", H, T, T)
    # coefficients of each component of the reset's deviation, degree <= 2 in v
    E = np.stack([linear_poly(float(e0[i]), JT[i], 2) + tensor_coeffs(0.5 * HT[i], 2) for i in range(n)])
    P = np.asarray(S_plus, float) @ E
    p = np.zeros(len(space(n, D)))        # V+(v) = e(v)' S_plus e(v), degree 4
    for i in range(n):
        p += times_fixed(E[i], 2, n, 0, 2, D) @ P[i]
    one = np.zeros(len(space(n, D))); one[0] = 1.0
    ball = one - squared_norm(n, D)                     # 1 - v'v
    g = linear_poly(gx / na, a / na, D)
    sdp = Sdp()
    gam = sdp.free(1)
    sdp.cost[gam] = np.array([1.0])
    sig = sdp.gram(len(exponents(n, 0, 1)))
    mu = sdp.free(len(exponents(n, 0, D - 1)))
    Gm, s = gram_map(n, 0, D // 2, D)
    Q = sdp.gram(s)
    sdp.equal({gam: one[:, None], sig: -gram_times_fixed(ball, 2, n, 0, 1, D),
               mu: -times_fixed(g, 1, n, 0, D - 1, D), Q: -Gm}, p)
    z, _ = sdp.solve(chain_cached(opt.sos.solver), gam)
    return np.inf if z is None else max(float(z[0]), 0.0)


def sos_jump_ok(sys: System, A, rhoA: np.ndarray, B, rhoB: np.ndarray, opt) -> bool:
    """The ``sos`` certifier's jump condition: every slice of the last ``impact_window`` of A (a
    TVLQR grid) that meets the guard maps, through the reset's Taylor polynomial, into B's funnel
    at its start (where the policy restarts its clock at a strike, early or late), certified by
    one SDP per slice (:func:`sos_jump_bound`)."""
    G = len(A.t)
    w = max(2, int(round(opt.impact_window * (G - 1))))
    for k in range(G - 1 - w, G):
        if rhoA[k] <= 0:
            return False
        if sos_jump_bound(sys, A.x0[k], A.S[k], float(rhoA[k]), B.x0[0], B.S[0], opt) > rhoB[0]:
            return False
    return True
