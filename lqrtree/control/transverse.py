"""Transverse coordinates around a hybrid limit cycle, and the periodic Riccati on them.

A limit cycle x*(tau), tau in [0, T], is cut by moving sections (Manchester 2011, arXiv 1010.2241;
Drake's MATLAB ``TransversalSurface``)

    S(tau) = {x : z(tau)' D^-1 (x - x*(tau)) = 0},      z(tau)' D^-1 f*(tau) > 0,

in coordinates y = D^-1 x scaled by the region's margins D, so that distances and the chart's
validity are measured in units of the region.  The step's last section is the guard and the first
one its image under the reset, so a state on S(T) strikes exactly there and lands on S(0): the jump
needs no timing term.  A state's phase tau(x) is the section it lies on; its transverse part is

    x_perp = Pi(tau) D^-1 (x - x*(tau))   in R^{n-1},

Pi's rows an orthonormal basis of z's complement that turns smoothly with z (the rotation taking a
fixed w to z, Drake's construction).  Along the flow tau' = z'y' / (z'f* - z_tau' dy), so the chart
holds while z'f* - z_tau'(y - y*) > 0 (:meth:`TransverseFrame.chart_margin`).  Linearised,

    x_perp' = A_perp x_perp + B_perp du,
    A_perp = Pi_tau Pi' + Pi A Pi' - Pi f* (z'A Pi' + z_tau' Pi') / (z'f*),
    B_perp = Pi B - Pi f* z'B / (z'f*),

and the jump is x_perp(0+) = F x_perp(T-), F = Pi(0) D^-1 (dReset/dx) D Pi(T)'.  The periodic
Riccati (the paper's Alg. 1 on this system) gives S_perp(tau) and u = u*(tau) - K_perp(tau) x_perp.
A phase error is no error here: the funnel x_perp' S_perp x_perp <= rho(tau) holds every phase.

The section normals are chosen as Drake's ``z_opt`` does: near the flow's direction, fixed at the
two ends, turning as slowly as the flow allows (the chart's radius is z'f* / |z_tau|), by SLSQP
on a coarse grid and a cubic spline between.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import minimize

from ..integrate import rk4_step
from ..systems.base import System
from .tvlqr import GridSolution


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def design_normals(t: np.ndarray, fy: np.ndarray, z_start: np.ndarray, z_end: np.ndarray,
                   coarse: int = 33, power: float = 4.0, smooth: float = 1e-4,
                   min_transversality: float = 0.2) -> tuple[np.ndarray, np.ndarray, dict]:
    """Unit section normals z (G, n) and dz/dtau on the grid ``t`` for the flow ``fy`` (scaled
    coordinates): z(0) = z_start, z(T) = z_end, z' f^ >= ``min_transversality`` (f^ = f/|f|), and
    the p-norm over the step of |dz/dtau| / (z'f) -- the inverse of the chart's radius -- as small
    as it goes (plus a little curvature penalty, so that the spline between coarse points is
    tame).  Returns (z, zd, info) with the chart radius z'f/|zd| measured on the fine grid."""
    T = t[-1] - t[0]
    s = np.linspace(t[0], t[-1], coarse)
    f_c = np.stack([np.interp(s, t, fy[:, i]) for i in range(fy.shape[1])], axis=1)
    fh = _unit(f_c)
    z0, z1 = _unit(np.asarray(z_start, float)), _unit(np.asarray(z_end, float))
    if z0 @ fh[0] <= 0 or z1 @ fh[-1] <= 0:
        raise ValueError("the end sections are not crossed by the flow in its direction")
    # first guess: the flow's direction, turned into the end normals over the first and last fifth
    b = np.clip(1 - np.minimum(s - s[0], s[-1] - s) / (0.2 * T), 0, 1)[:, None]
    end = np.where((s - s[0] < s[-1] - s)[:, None], z0, z1)
    v0 = _unit((1 - b) * fh + b * end)[1:-1]
    n = fy.shape[1]
    ds = s[1] - s[0]

    def zs(v):
        return np.concatenate([z0[None], _unit(v.reshape(-1, n)), z1[None]])

    def cost(v):
        z = zs(v)
        zd = np.gradient(z, ds, axis=0)
        zdd = np.gradient(zd, ds, axis=0)
        inv_r = np.linalg.norm(zd, axis=1) / np.einsum("ki,ki->k", z, f_c)
        return (np.mean(inv_r ** power)) ** (1 / power) + smooth * np.mean(np.sum(zdd ** 2, axis=1))

    cons = {"type": "ineq", "fun": lambda v: np.einsum("ki,ki->k", zs(v), fh)[1:-1] - min_transversality}
    res = minimize(cost, v0.ravel(), method="SLSQP", constraints=[cons],
                   options={"maxiter": 300, "ftol": 1e-9})
    zc = zs(res.x if np.all(np.isfinite(res.x)) else v0.ravel())
    spl = CubicSpline(s, zc, axis=0)
    zr, zdr = spl(t), spl(t, 1)
    nrm = np.linalg.norm(zr, axis=1, keepdims=True)
    z = zr / nrm
    zd = (zdr - z * np.einsum("ki,ki->k", z, zdr)[:, None]) / nrm
    radius = np.einsum("ki,ki->k", z, fy) / np.maximum(np.linalg.norm(zd, axis=1), 1e-12)
    if np.any(np.einsum("ki,ki->k", z, fy) <= 0):
        raise RuntimeError("the designed sections are not transversal to the flow everywhere")
    return z, zd, {"chart_radius_min": float(radius.min()), "chart_radius_median": float(np.median(radius)),
                   "solver_success": bool(res.success), "coarse": coarse}


def _rotation_basis(z: np.ndarray, zd: np.ndarray, w: np.ndarray, W: np.ndarray):
    """Pi(z) (..., n-1, n): rows W_j - (W_j'z)/(1 + w'z) (w + z), the rotation taking w to z applied
    to a fixed basis W of w's complement (orthonormal for every z with w'z > -1), and dPi/dtau."""
    c = 1.0 + z @ w                                            # (...,)
    wz = w + z                                                 # (..., n)
    a = z @ W.T                                                # (..., n-1): W_j'z
    ad = zd @ W.T
    cd = zd @ w
    Pi = W - (a / c[..., None])[..., None] * wz[..., None, :]
    Pid = -((ad[..., None] * wz[..., None, :] + a[..., None] * zd[..., None, :]) / c[..., None, None]
            - (a * cd[..., None] / c[..., None] ** 2)[..., None] * wz[..., None, :])
    return Pi, Pid


@dataclass
class TransverseFrame:
    """The moving sections along one step of a cycle, on the cycle's grid ``t`` (phase tau)."""

    t: np.ndarray        # (G,)
    x0: np.ndarray       # (G, n) the cycle
    xd0: np.ndarray      # (G, n) its velocity
    u0: np.ndarray       # (G, m)
    D: np.ndarray        # (n,) coordinate scales
    z: np.ndarray        # (G, n) unit normals, scaled coordinates
    zd: np.ndarray       # (G, n) dz/dtau
    w: np.ndarray        # (n,) the fixed vector Pi is rotated from
    info: dict

    def __post_init__(self):
        n = len(self.D)
        # a basis of w's complement (rows), fixed
        q, _ = np.linalg.qr(np.column_stack([self.w, np.eye(n)]))
        self.W = q[:, 1:n].T * np.sign(q[:, 0] @ self.w)
        self.Pi, self.Pid = _rotation_basis(self.z, self.zd, self.w, self.W)
        self.h = float(self.t[1] - self.t[0])
        self._v = np.concatenate([self.x0, self.z], axis=1)
        self._vd = np.concatenate([self.xd0, self.zd], axis=1)

    @property
    def period(self) -> float:
        return float(self.t[-1] - self.t[0])

    # ---- interpolation along the phase --------------------------------------------------------
    def at(self, tau: np.ndarray):
        """(i0, a, x*, f*, z, z_tau) at phases tau (B,): cubic Hermite between grid rows; beyond the
        ends x* is continued along its end velocity and z held."""
        tau = np.asarray(tau, float)
        G = len(self.t)
        g = (tau - self.t[0]) / self.h
        i0 = np.clip(np.floor(g).astype(int), 0, G - 2)
        a = np.clip(g - i0, 0.0, 1.0)
        beyond = tau - np.clip(tau, self.t[0], self.t[-1])
        n = self.x0.shape[1]
        v, vd = _hermite(self._v, self._vd, i0, a, self.h)       # state and normal in one pass
        x, xd, z, zt = v[:, :n], vd[:, :n], v[:, n:], vd[:, n:]
        end = np.where(beyond > 0, i0 + 1, i0)
        late = beyond != 0
        if late.any():
            x = x + beyond[:, None] * self.xd0[end]
            xd = np.where(late[:, None], self.xd0[end], xd)
            zt = np.where(late[:, None], 0.0, zt)
        nz = np.linalg.norm(z, axis=1, keepdims=True)
        z = z / nz
        zt = (zt - z * np.einsum("bi,bi->b", z, zt)[:, None]) / nz
        return i0, a, x, xd, z, zt

    def phase(self, X: np.ndarray, guess: np.ndarray | None = None, iterations: int = 3,
              search: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(tau, found) of states X (B, n): the section each lies on.  From ``guess`` (e.g. the
        last sample's phase) by Newton steps on h(tau) = z'(y - y*); where that does not settle
        on a root (or without a guess), by a global search for the sign change of h nearest in the
        scaled metric (with one extra row before the start and after the end, along the end
        velocities, for states a little early or late), then Newton steps.  ``found`` is False
        where no section crosses near the state (then tau is the nearest grid row's).  ``search``
        (a mask) limits the global search to those rows; the others keep their guess."""
        X = np.atleast_2d(np.asarray(X, float))
        tau = np.empty(len(X))
        found = np.zeros(len(X), dtype=bool)
        todo = np.arange(len(X))
        if guess is not None:
            tau[:], found[:] = np.broadcast_to(np.asarray(guess, float), (len(X),)), True
            tau, res = self._newton(X, tau, found, iterations)
            bad = res > 1e-6
            found &= ~bad
            todo = np.nonzero(bad if search is None else bad & search)[0]
        if len(todo):
            t2, f2 = self._search(X[todo])
            t2, res = self._newton(X[todo], t2, f2, iterations)
            tau[todo], found[todo] = t2, f2 & (res <= 1e-6)
        return tau, found

    def _newton(self, X, tau, live, iterations):
        """Newton steps (at most one grid interval each) on the rows ``live``; returns (tau, |h|),
        |h| = inf where h does not fall with tau there (no chart)."""
        lo, hi = self.t[0] - self.h, self.t[-1] + self.h
        for it in range(iterations + 1):
            _, _, x, xd, z, zt = self.at(tau)
            y = (X - x) / self.D
            hval = np.einsum("bi,bi->b", z, y)
            dh = np.einsum("bi,bi->b", zt, y) - np.einsum("bi,bi->b", z, xd / self.D)
            step = np.where(live & (dh < 0), -hval / np.where(dh < 0, dh, -1.0), 0.0)
            if it == iterations:
                break
            tau = np.clip(tau + np.clip(step, -self.h, self.h), lo, hi)
        res = np.where(live & (dh < 0), np.abs(hval), np.inf)
        return tau, res

    def _search(self, X):
        D = self.D
        rows_x = np.concatenate([[self.x0[0] - self.h * self.xd0[0]], self.x0, [self.x0[-1] + self.h * self.xd0[-1]]])
        rows_z = np.concatenate([self.z[:1], self.z, self.z[-1:]])
        rows_t = np.concatenate([[self.t[0] - self.h], self.t, [self.t[-1] + self.h]])
        tau = np.empty(len(X))
        found = np.zeros(len(X), dtype=bool)
        chunk = 512
        for s in range(0, len(X), chunk):
            Y = (X[s:s + chunk, None, :] - rows_x[None]) / D
            hv = np.einsum("bgi,gi->bg", Y, rows_z)
            dist = np.linalg.norm(Y, axis=2)
            cross = (hv[:, :-1] >= 0) & (hv[:, 1:] < 0)
            score = np.where(cross, np.minimum(dist[:, :-1], dist[:, 1:]), np.inf)
            k = np.argmin(score, axis=1)
            b = np.arange(len(k))
            ok = np.isfinite(score[b, k])
            frac = hv[b, k] / np.where(ok, hv[b, k] - hv[b, k + 1], 1.0)
            near = np.argmin(dist, axis=1)
            tau[s:s + chunk] = np.where(ok, rows_t[k] + frac * self.h, rows_t[near])
            found[s:s + chunk] = ok
        return tau, found

    def basis(self, tau: np.ndarray):
        """(x*, f*, z, z_tau, Pi, Pi_tau) at phases tau."""
        _, _, x, xd, z, zt = self.at(tau)
        Pi, Pid = _rotation_basis(z, zt, self.w, self.W)
        return x, xd, z, zt, Pi, Pid

    def coordinates(self, X: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """x_perp (B, n-1) of states X at their phases tau."""
        x, _, _, _, Pi, _ = self.basis(tau)
        return np.einsum("bij,bj->bi", Pi, (X - x) / self.D)

    def lift(self, tau: np.ndarray, xp: np.ndarray) -> np.ndarray:
        """States x = x*(tau) + D Pi(tau)' x_perp on the sections."""
        x, _, _, _, Pi, _ = self.basis(np.broadcast_to(tau, xp.shape[:1]))
        return x + self.D * np.einsum("bji,bj->bi", Pi, xp)

    def chart_margin(self, X: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """z'f* - z_tau'(y - y*) at the states: the chart is valid (tau' > 0 under the flow of a
        state moving like the nominal) where it is positive."""
        _, _, x, xd, z, zt = self.at(tau)
        return np.einsum("bi,bi->b", z, xd / self.D) - np.einsum("bi,bi->b", zt, (X - x) / self.D)


def _hermite(v, vd, i0, a, h):
    """Cubic Hermite value and derivative between rows i0 and i0+1 at fraction a."""
    a = a[:, None]
    a2 = a * a
    a3 = a2 * a
    p0, p1, d0, d1 = v[i0], v[i0 + 1], vd[i0], vd[i0 + 1]
    dp = p1 - p0
    val = p0 + (3 * a2 - 2 * a3) * dp + h * ((a3 - 2 * a2 + a) * d0 + (a3 - a2) * d1)
    der = (6 * a - 6 * a2) / h * dp + (3 * a2 - 4 * a + 1) * d0 + (3 * a2 - 2 * a) * d1
    return val, der


def frame_for_cycle(sys: System, sol: GridSolution, scale: np.ndarray | None = None, **design) -> TransverseFrame:
    """Sections along a walker's step: the guard's normal at the end, its image under the reset at
    the start, scaled by ``scale`` (default: the system's region margins)."""
    D = np.asarray(scale if scale is not None else getattr(sys, "REGION_MARGIN", np.ones(sys.n)), float)
    fy = sol.xd0 / D
    n_end = sys.guard_gradient(sol.x0[-1]) * D          # the guard's normal in y = D^-1 x
    n_end = -n_end if n_end @ fy[-1] < 0 else n_end
    # the image of the guard's tangent plane under the reset, and its normal
    J = sys.reset_jacobian(sol.x0[-1])
    tangent = np.linalg.svd(n_end[None])[2][1:]               # rows span n_end's complement
    image = (np.diag(1 / D) @ J @ np.diag(D) @ tangent.T).T
    n_start = np.linalg.svd(image)[2][-1]
    n_start = -n_start if n_start @ fy[0] < 0 else n_start
    z, zd, info = design_normals(sol.t, fy, n_start, n_end, **design)
    w = _unit(np.median(z, axis=0))
    if np.any(z @ w <= -0.9):
        raise RuntimeError("the section normals turn too far for one rotation frame")
    return TransverseFrame(sol.t.copy(), sol.x0.copy(), sol.xd0.copy(), sol.u0.copy(), D, z, zd, w, info)


@dataclass
class TransverseLQR:
    """The periodic transverse Riccati's solution on the frame's grid."""

    frame: TransverseFrame
    A: np.ndarray        # (G, n-1, n-1)
    B: np.ndarray        # (G, n-1, m)
    S: np.ndarray        # (G, n-1, n-1)
    Sdot: np.ndarray     # (G, n-1, n-1) dS/dtau
    K: np.ndarray        # (G, m, n-1)
    F: np.ndarray        # (n-1, n-1) the jump
    info: dict


def transverse_linearization(sys: System, fr: TransverseFrame) -> tuple[np.ndarray, np.ndarray]:
    """(A_perp, B_perp) on the grid (module docstring)."""
    A, B = sys.jacobians(fr.x0, fr.u0)
    D = fr.D
    Ay = A * D[None, None, :] / D[None, :, None]
    By = B / D[None, :, None]
    fy = fr.xd0 / D
    Pi, Pid = fr.Pi, fr.Pid
    zf = np.einsum("ki,ki->k", fr.z, fy)
    Pf = np.einsum("kij,kj->ki", Pi, fy)                        # (G, n-1)
    PiT = np.swapaxes(Pi, 1, 2)
    dtau_dx = (np.einsum("ki,kij,kjl->kl", fr.z, Ay, PiT) + np.einsum("ki,kil->kl", fr.zd, PiT)) / zf[:, None]
    Ap = Pid @ PiT + Pi @ Ay @ PiT - Pf[:, :, None] * dtau_dx[:, None, :]
    Bp = Pi @ By - Pf[:, :, None] * (np.einsum("ki,kim->km", fr.z, By) / zf[:, None])[:, None, :]
    return Ap, Bp


def jump_map(sys: System, fr: TransverseFrame) -> np.ndarray:
    """F = Pi(0) D^-1 dReset D Pi(T)': the linearised reset between the last and first sections."""
    J = sys.reset_jacobian(fr.x0[-1])
    return fr.Pi[0] @ np.diag(1 / fr.D) @ J @ np.diag(fr.D) @ fr.Pi[-1].T


def _riccati_rhs(S, A, B, Q, Rinv):
    SB = S @ B
    return -(Q - SB @ Rinv @ SB.T + S @ A + A.T @ S)


def periodic_riccati(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, F: np.ndarray, h: float,
                     tol: float = 1e-8, max_iter: int = 500, substeps: int = 4):
    """Periodic solution of -S' = Q + S A + A'S - S B R^-1 B'S on a uniform grid (spacing h) with
    the jump S(T) = F' S(0) F: sweeps backwards (RK4, ``substeps`` per interval, A, B, Q linear in
    between) until S(T) settles.  With B = 0 it is the periodic Lyapunov equation of A.  Returns
    (S, dS/dtau, history of relative changes)."""
    Rinv = np.linalg.inv(R)
    G, p = A.shape[0], A.shape[1]
    hs = h / substeps

    def at(k, a):
        return ((1 - a) * A[k] + a * A[k + 1], (1 - a) * B[k] + a * B[k + 1], (1 - a) * Q[k] + a * Q[k + 1])

    def sweep(S_end):
        S = np.empty((G, p, p))
        S[-1] = S_end
        for k in range(G - 2, -1, -1):
            P = S[k + 1]
            for j in range(substeps):
                a1, a0 = (substeps - j) / substeps, (substeps - j - 1) / substeps
                # backwards: the step's start is the interval's later end
                ABQ = {0.0: at(k, a1), 0.5: at(k, 0.5 * (a0 + a1)), 1.0: at(k, a0)}
                P = rk4_step(lambda P, s: _riccati_rhs(P, *ABQ[s], Rinv), P, -hs)
                P = 0.5 * (P + P.T)
            S[k] = P
        return S

    S_end = Q[-1].copy()
    history = []
    for _ in range(max_iter):
        S = sweep(S_end)
        new = F.T @ S[0] @ F
        new = 0.5 * (new + new.T)
        history.append(float(np.linalg.norm(new - S_end) / max(1.0, np.linalg.norm(S_end))))
        S_end = new
        if history[-1] < tol:
            break
    S = sweep(S_end)
    SB = S @ B
    Sdot = -(Q - SB @ Rinv @ np.swapaxes(SB, 1, 2) + S @ A + np.swapaxes(A, 1, 2) @ S)
    return S, Sdot, history


def periodic_transverse_lqr(sys: System, fr: TransverseFrame, Q=None, R=None, tol: float = 1e-8,
                            max_iter: int = 500, substeps: int = 4) -> TransverseLQR:
    """Alg. 1 on the transverse system (:func:`periodic_riccati`, the jump F of
    :func:`jump_map`); Q_perp = Pi D Q D Pi' is the full-state Q restricted to the section."""
    Q = sys.Q if Q is None else np.asarray(Q, float)
    R = sys.R if R is None else np.asarray(R, float)
    Ap, Bp = transverse_linearization(sys, fr)
    DQD = fr.D[:, None] * Q * fr.D[None, :]
    Qp = fr.Pi @ DQD @ np.swapaxes(fr.Pi, 1, 2)
    F = jump_map(sys, fr)
    G, p = len(fr.t), Ap.shape[1]
    S, Sdot, history = periodic_riccati(Ap, Bp, Qp, R, F, fr.h, tol, max_iter, substeps)
    K = np.linalg.solve(R, np.swapaxes(Bp, 1, 2) @ S)
    # the discrete closed-loop return map of the linear transverse system (its Floquet moduli)
    Phi = np.eye(p)
    for k in range(G - 1):
        Phi = _expm_step(Ap[k] - Bp[k] @ K[k], Ap[k + 1] - Bp[k + 1] @ K[k + 1], fr.h) @ Phi
    moduli = np.sort(np.abs(np.linalg.eigvals(F @ Phi)))[::-1]
    info = {"iterations": len(history), "converged": history[-1] < tol, "final_change": history[-1],
            "floquet_moduli": moduli.tolist(), "S_eig_min": float(np.linalg.eigvalsh(S).min()),
            "S_eig_max": float(np.linalg.eigvalsh(S).max()), **fr.info}
    return TransverseLQR(fr, Ap, Bp, S, Sdot, K, F, info)


def closed_loop_form(L: "TransverseLQR", decay: float = 1.0, QV: np.ndarray | None = None,
                     tol: float = 1e-10):
    """(S_V, dS_V/dtau): the periodic Lyapunov form of the transverse closed loop shifted by
    ``decay``, -S_V' = S_V M + M' S_V + Q_V with M = A_cl + decay/2 I and S_V(T) = F' S_V(0) F
    (default Q_V = I, region units).  Along the linear flow V = x_perp' S_V x_perp then falls at
    least at rate ``decay`` in every direction, and the linear jump keeps it; the periodic
    solution exists while the largest Floquet modulus times exp(decay T / 2) is below 1.

    Why not the cost-to-go S: around a walker it is conditioned ~1e7 (the energy is barely
    reachable through the hip), and along the flow it falls at ~1e-5 of itself in that direction,
    too little to absorb the reset's and the flow's nonlinearity at any positive level."""
    G, p = L.S.shape[0], L.S.shape[1]
    M = L.A - L.B @ L.K + 0.5 * decay * np.eye(p)
    QV = np.broadcast_to(np.eye(p) if QV is None else QV, (G, p, p))
    S, Sdot, hist = periodic_riccati(M, np.zeros((G, p, 1)), QV, np.eye(1), L.F, L.frame.h, tol)
    if not hist[-1] < tol:
        raise RuntimeError(f"the shifted closed loop is not contracting at decay {decay:g}")
    return S, Sdot


def _expm_step(A0, A1, h):
    """Transition matrix of x' = A(t) x over one grid interval (RK4 with A linear in between)."""
    A = {0.0: A0, 0.5: 0.5 * (A0 + A1), 1.0: A1}
    return rk4_step(lambda P, s: A[s] @ P, np.eye(len(A0)), h)


def transverse_law(L: TransverseLQR, sys: System, X: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """u = sat(u*(tau) - K_perp(tau) x_perp) at states X of phases tau (clipped to the step)."""
    fr = L.frame
    tc = np.clip(tau, fr.t[0], fr.t[-1])
    xp = fr.coordinates(X, tc)
    g = (tc - fr.t[0]) / fr.h
    i0 = np.clip(np.floor(g).astype(int), 0, len(fr.t) - 2)
    a = np.clip(g - i0, 0.0, 1.0)
    K = (1 - a)[:, None, None] * L.K[i0] + a[:, None, None] * L.K[i0 + 1]
    u0 = (1 - a)[:, None] * fr.u0[i0] + a[:, None] * fr.u0[i0 + 1]
    return sys.saturate(u0 - np.einsum("bij,bj->bi", K, xp))


class TransversePolicy:
    """The transverse law as a batched policy ``policy(t, X) -> U`` for the hybrid simulator or any
    host that hands it states: each loop's phase by Newton from its last sample's, from the first
    section after a strike seen in the state stream (``sys.impact_detected``), by the global search
    on its first call.  It never reads the clock."""

    def __init__(self, sys: System, L: TransverseLQR):
        self.sys, self.L = sys, L
        self.reset()

    #: loops off every chart search for their section again only every this many calls (the
    #: global search dominates a rollout's cost otherwise)
    search_every: int = 10

    def reset(self):
        self.tau, self.x, self.lost, self.calls = None, None, None, 0

    def select(self, keep):
        """Keep only the loops ``keep`` (mask or indices)."""
        if self.tau is not None:
            self.tau, self.x, self.lost = self.tau[keep], self.x[keep], self.lost[keep]

    def __call__(self, t, X):
        X = np.atleast_2d(np.asarray(X, float))
        guess, search = None, None
        if self.tau is not None and len(self.tau) == len(X):
            guess = np.where(self.sys.impact_detected(self.x, X), self.L.frame.t[0], self.tau)
            search = ~self.lost | (self.calls % self.search_every == 0)
        self.calls += 1
        self.tau, found = self.L.frame.phase(X, guess, iterations=2, search=search)
        self.lost = ~found
        self.x = X.copy()
        return transverse_law(self.L, self.sys, X, self.tau)


def closed_loop_cycle(sys: System, L: TransverseLQR, periods: int = 15, rtol: float = 1e-9,
                      tol: float = 1e-8) -> GridSolution:
    """The periodic orbit of the continuous closed loop under the transverse law, on a uniform grid
    of as many rows as the frame: an exact solution of the dynamics (to ``rtol``) that starts on
    the first section and strikes at the end, with u0 the law along it and xd0 = f(x0, u0).

    Why: the collocated cycle solves the dynamics only at its knots; between them its interpolant's
    velocity differs from f, and at a funnel's tip that drift is a first-order term in dV/dt that
    no positive level survives.  The closed loop converges to an orbit next to it (its Floquet
    moduli are well inside the unit circle), and the funnel is built around that orbit instead."""
    from scipy.integrate import solve_ivp
    fr = L.frame
    T = fr.period

    def u_of(x, tau_hint):
        tau, _ = fr.phase(x[None], None if tau_hint is None else np.array([tau_hint]))
        return transverse_law(L, sys, x[None], tau)[0]

    def rhs(t, x):
        return sys.f(x, u_of(x, min(t, T)))

    def strike(t, x):
        return sys.guard(x) if (t > 0.5 * T and sys.guard_active(x)) else 1.0
    strike.terminal, strike.direction = True, -1
    x = fr.x0[0].copy()
    for it in range(periods):
        r = solve_ivp(rhs, (0.0, 1.5 * T), x, events=strike, rtol=rtol, atol=rtol, method="DOP853",
                      dense_output=True)
        if not r.t_events[0].size:
            raise RuntimeError("the transverse closed loop does not strike within 1.5 periods")
        x_new = sys.reset(r.y_events[0][0])
        change = float(np.max(np.abs(x_new - x)))
        x = x_new
        if change < tol:
            break
    Tc = float(r.t_events[0][0])
    t = np.linspace(0.0, Tc, len(fr.t))
    X = r.sol(t).T
    X[-1] = r.y_events[0][0]
    U = np.array([u_of(xi, ti) for xi, ti in zip(X, t)])
    return GridSolution(t, X, U, sys.f(X, U), np.zeros((len(t), sys.n, sys.n)),
                        np.zeros((len(t), sys.n, sys.n)), np.zeros((len(t), sys.m, sys.n)))
