"""The ``sos`` verifier: sums-of-squares conditions on a Taylor-polynomial model of the closed loop.

This is the certificate of Tedrake et al. (2010, "LQR-trees") and of Drake's MATLAB
``sampledFiniteTimeVerification`` (Tobenkin, Manchester & Tedrake, "Invariant funnels around
trajectories using sum-of-squares programming"), imposed at sampled times of a branch.

Model
-----
At a time t_k the closed loop error dynamics zdot = f(x0 + z, sat(u0 - K z)) - xd0 is replaced,
region by region of the input saturation, by its degree-``sos_taylor_degree`` Taylor polynomial
in z (exact derivatives of ``sys.f_symbolic`` by pydrake.symbolic; a system without
``f_symbolic`` gets derivatives by central differences of its analytic Jacobians).  Every
program is written in whitened coordinates z = L^-T w (S = L L'), so that V = w'w and the level
sets of V are spheres; this keeps the SDPs well conditioned whatever the shape of S.

Input saturation (Tedrake 2010)
-------------------------------
The state space is split, input by input, into the unsaturated slab
u_min <= u0 - K z <= u_max and the two saturated half-spaces, each with its own (exact) Taylor
model: in a saturated region the input is the constant limit, so the model is the Taylor
polynomial of f(x0 + z, u_lim).  Each region's condition carries S-procedure multipliers
(SOS polynomials) on the linear inequalities that define it.  Regions that do not meet the set
being certified are dropped, so a funnel that never saturates costs one SOS constraint.
(Option ``sos_saturation="slab"`` instead restricts rho so that the set stays inside the
unsaturated slab; for the goal it is also the automatic fall-back when the region program fails
numerically.)

Goal (fixed point): Drake's ``RegionOfAttraction`` formulation, one SDP:
    maximise rho  s.t.  V^d (V - rho) + lambda_r Vdot_r - sum_j sigma_rj g_rj  is SOS  per region r,
with lambda_r free, sigma_rj SOS and g_rj >= 0 describing region r; it proves
Vdot = 0 (and z != 0) => V >= rho, hence Vdot < 0 on {0 < V < rho} (Vdot is negative definite at
the origin and continuous across the regions).

Branch (funnel): rho is certified at the sampled times t_k (every ``sos_time_stride``-th grid
point and the last one) and interpolated in between: by default exponentially (linear in log rho,
rhodot = c rho with c = ln(rho_k+1 / rho_k) / h), or linearly (``sos_interpolation="linear"``,
rhodot = (rho_k+1 - rho_k) / h).  On every interval the condition Vdot <= rhodot on the boundary
V = rho is imposed at both ends.  For a level rho at t_k one SDP gives an upper bound on the
largest Vdot on the boundary (the S-procedure multiplier lambda is free: the boundary is an
equality):
    minimise gamma  s.t.  gamma - Vdot_r + lambda_r (V - rho) - sum_j sigma_rj g_rj  is SOS  per r.
rho is found backwards in time, interval by interval: the far end caps rho_k (for exponential
interpolation rho_k <= rho_k+1 exp(-h gamma_k+1 / rho_k+1), which is always positive: a funnel
that must shrink fast backwards in time, as along saturated arcs, is never infeasible for it,
whereas a linear rho cannot shrink faster than by h rhodot), and the near-end condition is
solved for the largest rho_k by fixed-point steps and a bracketed (Illinois regula-falsi)
search in log rho; every accepted level is certified by a successful program.  An interval that
cannot be certified is split (down to single grid steps).  The nominal's defect
e = f(x0, u0) - xd0 at the grid points between the sampled times (the cubic interpolant is only
consistent with the dynamics at the collocation knots and midpoints) is bounded analytically,
|2 z'S e| <= 2 sqrt(rho) sqrt(e'Se), and added to the conditions of its interval
(``sos_defect_margin``); without it, thin funnels are not sound between the sampled times.
Only numbers change inside the search: the polynomial structure is built once per sampled time,
with numpy, and handed to MathematicalProgram as one linear equality constraint and a few PSD
Gram matrices.

Robustness: no initial rho has to be supplied: the search starts at the cap and shrinks;
a program that fails numerically counts as "not certified" (after trying the fall-back solver)
and shrinks the level; when nothing positive can be certified :class:`SosFailure` is raised with
the reason, which the planner counts as a failed branch.

The model is a Taylor polynomial, so - as in the papers - the certificate is exact for the model
and approximate for the true dynamics; funnels are also certified only at the sampled times.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from .control import GridSolution
from .sdp import (SosFailure, Sdp, chain_cached, exponents, gram_map, gram_times_fixed,
                  linear_poly, space, squared_norm, tensor_coeffs, times_fixed)
from .systems.base import System

__all__ = ["SosFailure", "sos_rho", "sos_goal_rho", "sos_jump_bound", "taylor_closed_loop"]


# ==========================================================================================
# Taylor models of the closed loop
# ==========================================================================================
class _Derivatives:
    """Derivative tensors D_j of f(x, u) w.r.t. v = (x, u) up to a given order, at a point."""

    def __init__(self, sys: System, order: int):
        self.sys, self.order = sys, order
        self.n, self.m = sys.n, sys.m
        self.symbolic = callable(getattr(sys, "f_symbolic", None))
        if self.symbolic:
            with np.errstate(all="ignore"):     # numpy object arithmetic on Expressions
                self._build_symbolic()
        elif order > 3:
            raise ValueError(f"{sys.name}: Taylor degree > 3 needs sys.f_symbolic")

    def _build_symbolic(self):
        import pydrake.symbolic as sym
        n, m = self.n, self.m
        X = sym.MakeVectorContinuousVariable(n, "x")
        U = sym.MakeVectorContinuousVariable(m, "u")
        v = np.concatenate([X, U])
        f = np.asarray(self.sys.f_symbolic(X, U), dtype=object).reshape(n)
        f = np.array([e if isinstance(e, sym.Expression) else sym.Expression(e) for e in f],
                     dtype=object)
        layers = [f]
        cur = f
        for _ in range(self.order):
            flat = cur.reshape(-1)
            J = np.stack([sym.Jacobian(np.array([e]), v)[0] for e in flat])
            cur = J.reshape(cur.shape + (len(v),))
            layers.append(cur)
        self.vars = v
        self.shapes = [L.shape for L in layers]
        allexpr = np.concatenate([L.reshape(-1) for L in layers])
        const = np.array([len(e.GetVariables()) == 0 for e in allexpr], dtype=bool)
        self.values = np.zeros(len(allexpr))
        self.values[const] = [e.Evaluate() for e in allexpr[const]]
        self.var_idx = np.nonzero(~const)[0]
        self.var_expr = allexpr[~const].reshape(-1, 1)
        self._sym = sym

    def __call__(self, x: np.ndarray, u: np.ndarray) -> list[np.ndarray]:
        if self.symbolic:
            env = dict(zip(self.vars, np.concatenate([x, u]).astype(float)))
            vals = self.values.copy()
            if len(self.var_idx):
                vals[self.var_idx] = self._sym.Evaluate(self.var_expr, env).ravel()
            out, off = [], 0
            for shp in self.shapes:
                k = int(np.prod(shp))
                out.append(vals[off:off + k].reshape(shp))
                off += k
            return out
        return self._numeric(x, u)

    def _numeric(self, x, u):
        """Derivatives from the analytic Jacobians by central differences (no f_symbolic)."""
        n, m, sys = self.n, self.m, self.sys
        N = n + m
        v = np.concatenate([x, u])

        def J(V):
            A, B = sys.jacobians(V[..., :n], V[..., n:])
            return np.concatenate([A, B], axis=-1)

        out = [np.asarray(sys.f(x, u), dtype=float), J(v)]
        if self.order >= 2:
            h = 1e-4
            E = np.eye(N) * h
            Jp, Jm = J(v + E), J(v - E)                        # (N, n, N)
            D2 = np.moveaxis((Jp - Jm) / (2 * h), 0, -1)        # (n, N, N)
            out.append(0.5 * (D2 + np.swapaxes(D2, 1, 2)))
        if self.order >= 3:
            h = 2e-3
            E = np.eye(N) * h
            pp = J(v + E[:, None] + E[None, :]); pm = J(v + E[:, None] - E[None, :])
            mp = J(v - E[:, None] + E[None, :]); mm = J(v - E[:, None] - E[None, :])
            D3 = np.moveaxis((pp - pm - mp + mm) / (4 * h * h), (0, 1), (-2, -1))  # (n, N, N, N)
            perms = list(itertools.permutations((1, 2, 3)))
            out.append(sum(np.transpose(D3, (0,) + p) for p in perms) / len(perms))
        return out


_DERIV_CACHE: dict = {}


def _derivatives(sys: System, order: int) -> _Derivatives:
    key = (id(sys), order)
    hit = _DERIV_CACHE.get(key)
    if hit is None or hit.sys is not sys:
        hit = _DERIV_CACHE[key] = _Derivatives(sys, order)
    return hit


def _compose(Ds: list[np.ndarray], P: np.ndarray) -> list[np.ndarray]:
    """Homogeneous Taylor tensors (1/j!) D_j[P., ..., P.] of f(point + P y) in y."""
    out = []
    for j, D in enumerate(Ds):
        T = D
        for _ in range(j):          # contract the first remaining v-index; the new one goes last
            T = np.tensordot(T, P, axes=([1], [0]))
        out.append(T / math.factorial(j))
    return out


def taylor_closed_loop(sys: System, x0, u0, K, mode=None, degree: int = 3) -> list[np.ndarray]:
    """Taylor tensors F_j (j = 0..degree, F_j of shape (n,)+(n,)*j, including the 1/j!) of
    z -> f(x0 + z, u(z)) about z = 0, with u_i = u0_i - K_i z for unsaturated inputs
    (mode[i] = 0) and u_i = u_max_i / u_min_i for mode[i] = +1 / -1."""
    x0, u0, K = np.asarray(x0, float), np.asarray(u0, float), np.asarray(K, float)
    m = sys.m
    mode = (0,) * m if mode is None else tuple(mode)
    ustar = u0.copy()
    P = np.vstack([np.eye(sys.n), -K.copy()])
    for i, s in enumerate(mode):
        if s != 0:
            ustar[i] = sys.u_max[i] if s > 0 else sys.u_min[i]
            P[sys.n + i] = 0.0
    return _compose(_derivatives(sys, degree)(x0, ustar), P)


# ==========================================================================================
# the goal: region of attraction of the fixed point's LQR
# ==========================================================================================
def _whiten(S: np.ndarray) -> np.ndarray:
    """T with T' S T = I (z = T w)."""
    S = np.asarray(S, float)
    if not np.all(np.isfinite(S)):
        raise SosFailure("S is not finite")
    try:
        L = np.linalg.cholesky(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        raise SosFailure("S is not positive definite") from None
    return np.linalg.inv(L).T


def _vdot_coeffs(F: list[np.ndarray], S: np.ndarray, Sdot: np.ndarray | None, xd0: np.ndarray,
                 T: np.ndarray, D: int) -> list[np.ndarray]:
    """Homogeneous parts (degree 1..deg+1) of Vdot(w) = 2 z'S(f_cl(z) - xd0) + z'Sdot z, z = T w,
    as coefficient vectors over the monomials of degree <= D."""
    n = T.shape[0]
    TS = T.T @ S                     # (n, n): row index = w index
    out = []
    for j, Fj in enumerate(F):
        G = Fj - xd0 if j == 0 else Fj
        for _ in range(j):           # contract every z index of F_j with T
            G = np.tensordot(G, T, axes=([1], [0]))
        H = 2.0 * np.tensordot(TS, G, axes=([1], [0]))      # order j+1
        if j == 1 and Sdot is not None:
            H = H + T.T @ Sdot @ T
        out.append(tensor_coeffs(H, D))
    return out


def _input_forms(sys: System, u0: np.ndarray, K: np.ndarray, T: np.ndarray):
    """Per input: (u0_i, a_i = K_i T, |a_i|) with u_i(w) = u0_i - a_i w."""
    A = K @ T
    return [(float(u0[i]), A[i], float(np.linalg.norm(A[i]))) for i in range(sys.m)]


def _region_constraints(sys, forms, radius, mode):
    """Normalised linear g(w) >= 0 describing input mode ``mode`` on the ball |w| <= radius,
    omitting the ones that hold on the whole ball; None when the region misses the ball."""
    gs = []
    for i, s in enumerate(mode):
        u0, a, na = forms[i]
        lo_u, hi_u = u0 - radius * na, u0 + radius * na
        umin, umax = float(sys.u_min[i]), float(sys.u_max[i])
        if s == 0:
            if hi_u < umin or lo_u > umax:
                return None
            if hi_u > umax:   # u_max - u >= 0  :  (u_max - u0) + a w
                gs.append(((umax - u0) / na, a / na))
            if lo_u < umin:   # u - u_min >= 0  :  (u0 - u_min) - a w
                gs.append(((u0 - umin) / na, -a / na))
        elif s > 0:
            if hi_u <= umax:
                return None
            if lo_u < umax:   # u - u_max >= 0
                gs.append(((u0 - umax) / na, -a / na))
        else:
            if lo_u >= umin:
                return None
            if hi_u > umin:   # u_min - u >= 0
                gs.append(((umin - u0) / na, a / na))
    return gs


def _modes(m: int, saturation: str):
    if saturation == "slab":
        return [(0,) * m]
    return list(itertools.product((0, 1, -1), repeat=m))


def _goal_program(n, regions, d, lam_deg, D, chain):
    """maximise rho s.t. V^d (V - rho) + lambda_r Vdot_r - sum sigma_rj g_rj SOS for every r.
    regions: list of (vdot coefficient vector (degree <= D), [g coefficient vectors], has_origin)."""
    sp = space(n, D)
    # (w'w)^d (w'w - 1): coefficients of (w'w)^(d+1) and (w'w)^d
    ww = squared_norm(n, D)
    def power(p, k):
        out = np.zeros(len(sp)); out[0] = 1.0
        for _ in range(k):
            out = times_fixed(p, 2, n, 0, D - 2, D) @ out[: len(space(n, D - 2))]
        return out
    Vd = power(ww, d)
    Vd1 = power(ww, d + 1)
    sdp = Sdp()
    rho = sdp.free(1)
    sdp.cost[rho] = np.array([-1.0])
    for vdot, gs, has_origin in regions:
        lam = sdp.free(len(exponents(n, 0, lam_deg)))
        Mlam = times_fixed(vdot, D - lam_deg, n, 0, lam_deg, D)
        lo = 1 if has_origin else 0
        Gm, s = gram_map(n, lo, D // 2, D)
        Q = sdp.gram(s)
        blocks = {rho: -Vd[:, None], lam: Mlam, Q: -Gm}
        for g in gs:
            sdeg = (D - 1) // 2
            sig = sdp.gram(len(exponents(n, lo, sdeg)))
            blocks[sig] = -gram_times_fixed(g, 1, n, lo, sdeg, D)
        sdp.equal(blocks, -Vd1)
    z, why = sdp.solve(chain, rho)
    return (None, why) if z is None else (float(z[0]), None)


def _goal_degrees(lam_deg: int, vdeg: int) -> tuple[int, int]:
    """(d, D) of the goal program: (V^d (V - rho)) and lambda Vdot of the same (even) degree D."""
    d = max(0, (lam_deg + vdeg - 2) // 2)
    D = 2 * d + 2
    if lam_deg + vdeg > D:
        D += 2
    return d, D


def sos_goal_rho(sys: System, x0: np.ndarray, u0: np.ndarray, S: np.ndarray, K: np.ndarray,
                 opt) -> float:
    """Largest rho with Vdot < 0 on {0 < V <= rho}, V = xbar' S xbar, for the degree-
    ``sos_taylor_degree`` Taylor model of the (saturated) closed loop about the fixed point.

    Raises :class:`SosFailure` when nothing can be certified."""
    deg = int(getattr(opt, "sos_taylor_degree", 3))
    sat = getattr(opt, "sos_saturation", "regions")
    chain = chain_cached(getattr(opt, "sos_solver", "auto"))
    lam_pref = int(getattr(opt, "sos_goal_multiplier_degree", deg + 1))
    x0, u0 = np.asarray(x0, float), np.asarray(u0, float)
    K = np.atleast_2d(np.asarray(K, float))
    n, m = sys.n, sys.m
    vdeg = deg + 1
    if any(not (sys.u_min[i] < u0[i] < sys.u_max[i]) for i in range(m)):
        raise SosFailure("the goal's input is at its limit")
    T = _whiten(S)
    zero = np.zeros(n)
    forms = _input_forms(sys, u0, K, T)
    lin = (0,) * m
    F = {lin: taylor_closed_loop(sys, x0, u0, K, lin, deg)}
    # Vdot must be negative definite at the origin (then Vdot = 0 => V >= rho is enough)
    SA = S @ F[lin][1]
    if np.max(np.linalg.eigvalsh(T.T @ (SA + SA.T) @ T)) >= -1e-9:
        raise SosFailure("Vdot of the goal controller is not negative definite at the origin")
    # largest level whose ellipsoid stays inside the unsaturated slab
    rho_slab = np.inf
    for i, (ui, a, na) in enumerate(forms):
        if na > 0:
            margin = min(float(sys.u_max[i]) - ui, ui - float(sys.u_min[i]))
            rho_slab = min(rho_slab, (margin / na) ** 2)

    def vdot(mode, D):
        if mode not in F:
            F[mode] = taylor_closed_loop(sys, x0, u0, K, mode, deg)
        return sum(_vdot_coeffs(F[mode], S, None, zero, T, D))

    why = ""
    for lam_deg in dict.fromkeys([lam_pref, 2, 0]):     # fall back to smaller programs
        d, D = _goal_degrees(lam_deg, vdeg)
        rho0, why = _goal_program(n, [(vdot(lin, D), [], True)], d, lam_deg, D, chain)
        if rho0 is None or not rho0 > 0:
            continue
        if rho0 <= rho_slab:
            return float(rho0)                  # saturation is never active inside
        if sat == "slab":
            return float(rho_slab)
        # the region programs, with the regions that meet the ball of level rho0
        R = math.sqrt(rho0) * (1 + 1e-6)
        regions = []
        for mode in _modes(m, sat):
            gl = _region_constraints(sys, forms, R, mode)
            if gl is None:
                continue
            gs = [linear_poly(c0, a, 1) for c0, a in gl]
            regions.append((vdot(mode, D), gs, all(s == 0 for s in mode)))
        rho1, why1 = _goal_program(n, regions, d, lam_deg, D, chain)
        if rho1 is None or not rho1 > 0:
            return float(rho_slab)              # fall-back: the unsaturated slab
        # regions were selected inside the ball of level rho0: the certificate holds up to it
        return float(min(max(rho1, rho_slab), rho0))
    raise SosFailure(f"goal region-of-attraction program failed ({why})")


# ==========================================================================================
# a branch: the time-varying funnel
# ==========================================================================================
@dataclass
class _KnotModel:
    """Everything the level program at one sampled time needs, built once."""

    T: np.ndarray
    forms: list
    vdot: dict = field(default_factory=dict)       # mode -> (deg+1, ncoef) homogeneous parts


class _FunnelProgram:
    def __init__(self, sys: System, sol: GridSolution, opt):
        self.sys, self.sol = sys, sol
        self.deg = int(getattr(opt, "sos_taylor_degree", 3))
        self.sat = getattr(opt, "sos_saturation", "regions")
        self.lam_deg = int(getattr(opt, "sos_multiplier_degree", 2))
        vdeg = self.deg + 1
        D = max(vdeg, self.lam_deg + 2)
        self.D = D + (D % 2)
        self.n = sys.n
        self.chain = chain_cached(getattr(opt, "sos_solver", "auto"))
        self.models: dict[int, _KnotModel] = {}
        n, D = self.n, self.D
        self.Gm, self.s = gram_map(n, 0, D // 2, D)
        self.sdeg = (D - 2) // 2
        sph = squared_norm(n, D)                        # w'w - 1
        sph[0] = -1.0
        self.Mlam = times_fixed(sph, 2, n, 0, self.lam_deg, D)
        self.nlam = len(exponents(n, 0, self.lam_deg))
        self.degs = np.arange(1, vdeg + 1)
        self.last_reason = ""

    def model(self, k: int) -> _KnotModel:
        mdl = self.models.get(k)
        if mdl is None:
            sol = self.sol
            T = _whiten(sol.S[k])
            mdl = self.models[k] = _KnotModel(T, _input_forms(self.sys, sol.u0[k], sol.K[k], T))
        return mdl

    def _vdot(self, k: int, mode) -> np.ndarray:
        mdl = self.model(k)
        c = mdl.vdot.get(mode)
        if c is None:
            sol = self.sol
            F = taylor_closed_loop(self.sys, sol.x0[k], sol.u0[k], sol.K[k], mode, self.deg)
            c = mdl.vdot[mode] = np.stack(_vdot_coeffs(F, sol.S[k], sol.Sdot[k], sol.xd0[k],
                                                       mdl.T, self.D))
        return c

    def max_vdot(self, k: int, rho: float) -> float:
        """Certified upper bound on max Vdot over {V = rho} at grid index k (inf: not certified)."""
        mdl = self.model(k)
        r = math.sqrt(rho)
        scale = r ** self.degs
        sdp = Sdp()
        gam = sdp.free(1)
        sdp.cost[gam] = np.array([1.0])
        n, D = self.n, self.D
        one = np.zeros(len(space(n, D))); one[0] = 1.0
        count = 0
        for mode in _modes(self.sys.m, self.sat):
            gl = _region_constraints(self.sys, mdl.forms, r, mode)
            if gl is None:
                continue
            if gl and self.sat == "slab":
                self.last_reason = "the boundary leaves the unsaturated slab"
                return np.inf
            count += 1
            vd = scale @ self._vdot(k, mode)
            lam = sdp.free(self.nlam)
            Q = sdp.gram(self.s)
            blocks = {gam: one[:, None], lam: self.Mlam, Q: -self.Gm}
            for c0, a in gl:
                # g in w at level rho: c0 / r + a' w  (c0, a normalised by |a|; w on the unit sphere)
                g = linear_poly(c0 / r, a, 1)
                sig = sdp.gram(len(exponents(n, 0, self.sdeg)))
                blocks[sig] = -gram_times_fixed(g, 1, n, 0, self.sdeg, D)
            sdp.equal(blocks, vd)
        if count == 0:   # pragma: no cover - the unsaturated region always meets a small ball
            return np.inf
        z, why = sdp.solve(self.chain, gam)
        if z is None:
            self.last_reason = why or "solver failed"
            return np.inf
        return float(z[0])


def _knots(G: int, stride: int) -> list[int]:
    stride = max(1, int(stride))
    ks = list(range(0, G, stride))
    if ks[-1] != G - 1:
        ks.append(G - 1)
    return ks


@dataclass
class _Interval:
    """One interval [t_k, t_k + h] of the level search, ending at level r1 with far-end Vdot
    bound m1; the nominal's defects inside it at relative times ``tau`` (dn = sqrt(e'Se) > 0).
    Levels are searched in x = log rho_k."""

    prog: "_FunnelProgram"
    k: int
    h: float
    r1: float
    m1: float
    expo: bool                   #: exponential interpolation of rho (else linear)
    tau: np.ndarray
    dn: np.ndarray

    def __post_init__(self):
        self.log_r1 = math.log(self.r1)

    def need(self, x, mv):
        """required rhodot (or rate c, exponential) at rho_k = e^x given its Vdot bound mv."""
        r = math.exp(x)
        tau, dn = self.tau, self.dn
        if self.expo:
            lev = np.exp(x + tau * (self.log_r1 - x))
            dr = float(np.max(2 * dn / np.sqrt(lev))) if len(dn) else 0.0
            return max(mv / r, self.m1 / self.r1) + dr
        lev = r + tau * (self.r1 - r)
        dr = float(np.max(2 * dn * np.sqrt(lev))) if len(dn) else 0.0
        return max(mv, self.m1) + dr

    def psi(self, x):
        """required minus available rhodot at rho_k = e^x (<= 0: certified), the Vdot bound
        there and the requirement."""
        r = math.exp(x)
        mv = self.prog.max_vdot(self.k, r)
        req = self.need(x, mv)
        avail = (self.log_r1 - x) / self.h if self.expo else (self.r1 - r) / self.h
        return req - avail, mv, req

    def fixed_point(self, x, req):
        """The level at which the available rhodot would equal this requirement."""
        if self.expo:
            return self.log_r1 - self.h * req
        y = self.r1 - self.h * req
        return math.log(y) if y > 0 else x - math.log(4.0)


def _level_search(prog: "_FunnelProgram", k: int, h: float, r1: float, m1: float, opt,
                  tau: np.ndarray | None = None, dn: np.ndarray | None = None):
    """Largest certified rho_k for the interval [t_k, t_k + h] that ends at level r1, whose
    far-end bound on Vdot is m1.

    Interpolation "exponential": rho(t) = rho_k (r1/rho_k)^((t - t_k)/h), rhodot = c rho with
    c = ln(r1/rho_k)/h; "linear": rhodot = (r1 - rho_k)/h.  Both ends must satisfy
    Vdot <= rhodot on V = rho.  The nominal's defect e = f(x0, u0) - xd0 at the grid points
    inside the interval (relative times ``tau``, dn = sqrt(e'Se)) adds |2 z'S e| <= 2 sqrt(rho) dn
    at the level rho(t_j) there, on top of the larger of the two ends' bounds.
    Returns (rho_k, its Vdot bound) or (None, reason)."""
    tol = float(getattr(opt, "sos_rel_tol", 0.02))
    steps = int(getattr(opt, "sos_search_steps", 10))
    growth = float(getattr(opt, "growth", 4.0))
    floor = float(getattr(opt, "rho_floor", 1e-6))
    expo = getattr(opt, "sos_interpolation", "exponential") != "linear"
    if tau is None or dn is None or not np.any(dn > 0):
        tau, dn = np.zeros(0), np.zeros(0)
    else:
        keep = dn > 0
        tau, dn = tau[keep], dn[keep]
    t_k = prog.sol.t[k]
    # far end alone: Vdot(t_k+1) <= rhodot(t_k+1)
    cap = r1 * math.exp(-h * m1 / r1) if expo else r1 - h * m1
    cap = min(cap, growth * r1)
    if not cap > floor:
        return None, (f"Vdot > rhodot at t={t_k + h:.3f} for every rho(t={t_k:.3f})"
                      f" (max Vdot on the boundary {m1:.3g}, rho={r1:.3g})")
    iv = _Interval(prog, k, h, r1, m1, expo, tau, dn)
    x_hi = math.log(cap)
    p_hi, m_hi, req_hi = iv.psi(x_hi)
    if p_hi <= 0:
        return cap, m_hi
    lo, hi = _descend(iv, x_hi, p_hi, req_hi, tol, steps, math.log(floor))
    if lo is None:
        return None, (f"no level certified at t={t_k:.3f} down to {floor:g} "
                      f"({prog.last_reason or 'Vdot > rhodot'})")
    return _refine(iv, lo, hi, tol, steps)


def _descend(iv: _Interval, x_hi: float, p_hi: float, req_hi: float, tol: float, steps: int,
             x_floor: float):
    """Step 1 of the level search, from the uncertified x_hi down: fixed-point steps, then
    geometric ones, until a level is certified.  Returns ((x, psi, Vdot bound) of the certified
    level or None, (x, psi) of the lowest uncertified one)."""
    x, md = x_hi, req_hi
    for it in range(steps + 8):
        if np.isfinite(md):
            xn = min(iv.fixed_point(x, md), x - math.log(1.0 + tol))
            if it >= 3:                  # slow convergence: at least halve
                xn = min(xn, x - math.log(2.0))
        else:
            xn = x - math.log(4.0)       # program failed: shrink
        if xn < x_floor:
            break
        px, mx, mdx = iv.psi(xn)
        if px <= 0:
            return (xn, px, mx), (x_hi, p_hi)
        x, md = xn, mdx
        x_hi, p_hi = xn, px
    return None, (x_hi, p_hi)


def _refine(iv: _Interval, lo: tuple, hi: tuple, tol: float, steps: int):
    """Step 2 of the level search: Illinois regula falsi in log rho inside the bracket from the
    certified ``lo`` = (x, psi, Vdot bound) to the uncertified ``hi`` = (x, psi), to a relative
    ``tol``.  Returns (rho_k, its Vdot bound)."""
    (x_lo, p_lo, m_lo), (x_hi, p_hi) = lo, hi
    side = 0
    for _ in range(steps):
        if x_hi - x_lo <= math.log(1.0 + tol):
            break
        if np.isfinite(p_hi):
            xn = (x_lo * p_hi - x_hi * p_lo) / (p_hi - p_lo)
            w = x_hi - x_lo
            xn = min(max(xn, x_lo + 0.05 * w), x_hi - 0.05 * w)
        else:
            xn = 0.5 * (x_lo + x_hi)
        px, mx, _ = iv.psi(xn)
        if px <= 0:
            x_lo, p_lo, m_lo = xn, px, mx
            if side == -1 and np.isfinite(p_hi):
                p_hi *= 0.5
            side = -1
        else:
            x_hi, p_hi = xn, px
            if side == 1:
                p_lo *= 0.5
            side = 1
    return math.exp(x_lo), m_lo


def sos_rho(sys: System, sol: GridSolution, rho_final: float, opt, rng=None, abort=None) -> np.ndarray:
    """Funnel levels rho (G,) on the branch grid, rho[-1] = rho_final, certified by SOS programs at
    the sampled times (every ``sos_time_stride``-th grid point; an interval that cannot be
    certified is split, down to single grid steps) and interpolated in between
    (``sos_interpolation``: exponential, i.e. linear in log rho, or linear).

    Raises :class:`SosFailure` when no positive level can be certified, or when ``abort()``
    turns True between sampled times (a build out of time or interrupted)."""
    G = len(sol.t)
    if not rho_final > 0:
        raise SosFailure(f"end-set level {rho_final!r} is not positive")
    prog = _FunnelProgram(sys, sol, opt)
    regular = _knots(G, getattr(opt, "sos_time_stride", 4))
    b = G - 1
    r_b = float(rho_final)
    m_b = prog.max_vdot(b, r_b)
    if not np.isfinite(m_b):
        raise SosFailure(f"end set not certified at t={sol.t[-1]:.3f} ({prog.last_reason})")
    # defect of the nominal at the grid points between the sampled times (zero at collocation
    # knots and midpoints, not in between): |2 z'S e| <= 2 sqrt(rho) sqrt(e'Se) on V = rho
    if getattr(opt, "sos_defect_margin", True):
        e = np.asarray(sys.f(sol.x0, sol.u0), float) - sol.xd0
        dn = np.sqrt(np.maximum(np.einsum("gi,gij,gj->g", e, sol.S, e), 0.0))
    else:
        dn = np.zeros(G)
    ks, rs = [b], [r_b]
    while b > 0:
        if abort is not None and abort():
            raise SosFailure("stopped (the build's time is up or it was interrupted)")
        a = max(k for k in regular if k < b)
        while True:
            h = sol.t[b] - sol.t[a]
            r_a, m_a = _level_search(prog, a, h, r_b, m_b, opt,
                                     (sol.t[a + 1:b] - sol.t[a]) / h, dn[a + 1:b])
            if r_a is not None:
                break
            if b - a <= 1:
                raise SosFailure(m_a)
            a = b - (b - a) // 2             # split the interval and try the shorter one
        ks.append(a)
        rs.append(r_a)
        b, r_b, m_b = a, r_a, m_a
    ks, rs = np.array(ks[::-1]), np.array(rs[::-1])
    if getattr(opt, "sos_interpolation", "exponential") == "linear":
        rho = np.interp(sol.t, sol.t[ks], rs)
    else:
        rho = np.exp(np.interp(sol.t, sol.t[ks], np.log(rs)))
    rho[-1] = rho_final
    return rho


# ==========================================================================================
# the jump: a slice of the funnel through the reset map (a walker's heel strike)
# ==========================================================================================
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
    T = _whiten(S_minus) * math.sqrt(rho_minus)          # z = T v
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
    z, _ = sdp.solve(chain_cached(getattr(opt, "sos_solver", "auto")), gam)
    return np.inf if z is None else max(float(z[0]), 0.0)
