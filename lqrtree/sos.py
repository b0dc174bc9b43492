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
unsaturated slab; it is also the automatic fall-back when the region programs fail numerically.)

Goal (fixed point): Drake's ``RegionOfAttraction`` formulation, one SDP:
    maximise rho  s.t.  V^d (V - rho) + lambda_r Vdot_r - sum_j sigma_rj g_rj  is SOS  per region r,
with lambda_r free, sigma_rj SOS and g_rj >= 0 describing region r; it proves
Vdot = 0 (and z != 0) => V >= rho, hence Vdot < 0 on {0 < V < rho} (Vdot is negative definite at
the origin and continuous across the regions).

Branch (funnel): rho is piecewise linear between the sampled times t_k (every
``sos_time_stride``-th grid point and the last one).  On each interval [t_k, t_k+1] with slope
rhodot = (rho_k+1 - rho_k) / h the condition Vdot <= rhodot on the boundary V = rho is imposed at
both ends.  For a level rho at t_k one SDP gives an upper bound on the largest Vdot on the boundary:
    minimise gamma  s.t.  gamma - Vdot_r + lambda_r (V - rho) - sum_j sigma_rj g_rj  is SOS  per r,
(lambda_r free: the boundary is an equality).  rho is found backwards in time, interval by
interval: the far end caps rho_k <= rho_k+1 - h gamma_k+1, and the near end condition
rho_k + h gamma_k(rho_k) <= rho_k+1 is solved for the largest rho_k by a bracketed
(Illinois regula-falsi) search, every accepted level being certified by a successful program.
Only the SDP data (numbers) change inside the search: the polynomial structure is built once per
sampled time, with numpy, and handed to MathematicalProgram as one linear equality constraint
and a few PSD Gram matrices.

Robustness: no initial rho has to be supplied: the search starts at the cap and shrinks;
a program that fails numerically counts as "not certified" (after trying the fall-back solver)
and shrinks the level; when nothing positive can be certified :class:`SosFailure` is raised with
the reason, which the planner counts as a failed branch.

The model is a Taylor polynomial, so - as in the papers - the certificate is exact for the model
and approximate for the true dynamics; funnels are also certified only at the sampled times.
"""
from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from .control import GridSolution
from .systems.base import System

__all__ = ["SosFailure", "sos_rho", "sos_goal_rho", "taylor_closed_loop"]


class SosFailure(RuntimeError):
    """No positive level could be certified (the reason says where and why)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


# ==========================================================================================
# small numeric polynomial algebra (dense coefficient vectors over graded monomials)
# ==========================================================================================
@functools.lru_cache(maxsize=None)
def _exponents(nv: int, dmin: int, dmax: int) -> tuple[tuple[int, ...], ...]:
    """Exponent tuples of the monomials in nv variables of degree dmin..dmax, graded order."""
    out = []
    for d in range(dmin, dmax + 1):
        for c in itertools.combinations_with_replacement(range(nv), d):
            e = [0] * nv
            for i in c:
                e[i] += 1
            out.append(tuple(e))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _space(nv: int, D: int) -> dict:
    """Index of every monomial of degree <= D."""
    return {e: i for i, e in enumerate(_exponents(nv, 0, D))}


def _idx(space: dict, e) -> int:
    return space[tuple(int(a) for a in e)]


@functools.lru_cache(maxsize=None)
def _tensor_index(nv: int, d: int, D: int) -> np.ndarray:
    """For every index tuple of an order-d tensor (raveled), the monomial it multiplies."""
    sp = _space(nv, D)
    idx = np.empty(nv ** d, dtype=np.int64)
    for flat, tup in enumerate(itertools.product(range(nv), repeat=d)):
        e = [0] * nv
        for i in tup:
            e[i] += 1
        idx[flat] = sp[tuple(e)]
    return idx


def _tensor_coeffs(H: np.ndarray, D: int) -> np.ndarray:
    """Coefficients (over monomials of degree <= D) of the form sum H[i1..id] w_i1 ... w_id."""
    nv = H.shape[0] if H.ndim else 1
    size = len(_space(nv, D))
    if H.ndim == 0:
        c = np.zeros(size)
        c[0] = float(H)
        return c
    return np.bincount(_tensor_index(nv, H.ndim, D), weights=H.ravel(), minlength=size)


@functools.lru_cache(maxsize=None)
def _gram_map(nv: int, dmin: int, dmax: int, D: int) -> tuple[np.ndarray, int]:
    """Matrix mapping the upper-triangular entries of a Gram matrix Q over the monomials of degree
    dmin..dmax to the coefficients of m' Q m (over monomials of degree <= D)."""
    basis = _exponents(nv, dmin, dmax)
    s = len(basis)
    sp = _space(nv, D)
    iu, ju = np.triu_indices(s)
    M = np.zeros((len(sp), len(iu)))
    for col, (i, j) in enumerate(zip(iu, ju)):
        e = tuple(a + b for a, b in zip(basis[i], basis[j]))
        M[sp[e], col] += 1.0 if i == j else 2.0
    M.setflags(write=False)
    return M, s


@functools.lru_cache(maxsize=None)
def _shift_table(nv: int, dmin: int, dmax: int, gD: int, D: int) -> np.ndarray:
    """T[a, k] = index of (monomial a of degree dmin..dmax) * (monomial k of degree <= gD)."""
    basis = _exponents(nv, dmin, dmax)
    gexp = _exponents(nv, 0, gD)
    sp = _space(nv, D)
    T = np.empty((len(basis), len(gexp)), dtype=np.int64)
    for a, ea in enumerate(basis):
        for k, ek in enumerate(gexp):
            T[a, k] = sp[tuple(x + y for x, y in zip(ea, ek))]
    return T


def _times_fixed(h: np.ndarray, hD: int, nv: int, dmin: int, dmax: int, D: int) -> np.ndarray:
    """Matrix of a -> h * a for a free polynomial a over monomials of degree dmin..dmax."""
    T = _shift_table(nv, dmin, dmax, hD, D)
    M = np.zeros((len(_space(nv, D)), T.shape[0]))
    hh = h[: T.shape[1]]
    cols = np.repeat(np.arange(T.shape[0]), T.shape[1])
    np.add.at(M, (T.ravel(), cols), np.tile(hh, T.shape[0]))
    return M


def _gram_times_fixed(g: np.ndarray, gD: int, nv: int, dmin: int, dmax: int, D: int) -> np.ndarray:
    """Matrix mapping a Gram matrix's upper-triangular entries (basis degrees dmin..dmax) to the
    coefficients of (m' Q m) * g for a fixed polynomial g of degree <= gD."""
    G, _ = _gram_map(nv, dmin, dmax, 2 * dmax)          # coefficients of m'Qm, degree <= 2 dmax
    Tsh = _shift_table(nv, 0, 2 * dmax, gD, D)           # (monomial of m'Qm) * (monomial of g)
    M = np.zeros((len(_space(nv, D)), G.shape[1]))
    gg = g[: Tsh.shape[1]]
    for k in np.nonzero(gg)[0]:
        np.add.at(M, Tsh[:, k], gg[k] * G)
    return M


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
        f = np.array([sym.Expression(e) for e in f], dtype=object)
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
        const = np.array([e.is_constant() if hasattr(e, "is_constant") else
                          len(e.GetVariables()) == 0 for e in allexpr])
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
        for _ in range(j):          # contract the last un-contracted v-index with P, cycling
            T = np.tensordot(T, P, axes=([1], [0]))
            T = np.moveaxis(T, -1, 1) if T.ndim > 2 else T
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
# SDP plumbing
# ==========================================================================================
def _solver_chain(name: str):
    from pydrake.solvers import ClarabelSolver, CsdpSolver, MosekSolver, ScsSolver
    table = {"mosek": MosekSolver, "clarabel": ClarabelSolver, "csdp": CsdpSolver, "scs": ScsSolver}
    if name == "auto":
        order = ["mosek", "clarabel", "csdp", "scs"]
    else:
        if name not in table:
            raise ValueError(f"unknown SDP solver {name!r} (choose from auto, {', '.join(table)})")
        order = [name] + [k for k in ("clarabel", "csdp", "scs") if k != name]
    chain = []
    for k in order:
        s = table[k]()
        if s.available() and s.enabled():
            chain.append(s)
    if not chain:
        raise SosFailure("no SDP solver available")
    return chain[:2]                 # the preferred solver and one fall-back


@functools.lru_cache(maxsize=8)
def _chain_cached(name: str):
    return tuple(_solver_chain(name))


class _Sdp:
    """Linear equalities A z = b over blocks of free variables and PSD Gram matrices."""

    def __init__(self, nrows_hint: int = 0):
        self.cols: list[tuple[str, int]] = []     # (kind, size) per block
        self.ncol = 0
        self.rows: list[tuple[dict, np.ndarray]] = []
        self.cost: dict[int, np.ndarray] = {}

    def free(self, k: int) -> int:
        self.cols.append(("free", k))
        self.ncol += k
        return len(self.cols) - 1

    def gram(self, s: int) -> int:
        self.cols.append(("gram", s))
        self.ncol += s * (s + 1) // 2
        return len(self.cols) - 1

    def equal(self, blocks: dict[int, np.ndarray], b: np.ndarray) -> None:
        """sum_blocks M_block z_block = b."""
        self.rows.append((blocks, b))

    def solve(self, chain, target_block: int):
        from pydrake.solvers import MathematicalProgram
        last = None
        for solver in chain:
            prog = MathematicalProgram()
            zs, widths = [], []
            for kind, k in self.cols:
                if kind == "free":
                    z = prog.NewContinuousVariables(k)
                    zs.append(z)
                    widths.append(k)
                else:
                    Q = prog.NewSymmetricContinuousVariables(k)
                    if k == 1:
                        prog.AddBoundingBoxConstraint(0.0, np.inf, Q[0, 0])
                    else:
                        prog.AddPositiveSemidefiniteConstraint(Q)
                    z = Q[np.triu_indices(k)]
                    zs.append(z)
                    widths.append(len(z))
            offs = np.concatenate([[0], np.cumsum(widths)])
            allz = np.concatenate(zs)
            nrow = sum(len(b) for _, b in self.rows)
            A = np.zeros((nrow, len(allz)))
            bb = np.zeros(nrow)
            r = 0
            for blocks, b in self.rows:
                for blk, M in blocks.items():
                    A[r:r + len(b), offs[blk]:offs[blk + 1]] += M
                bb[r:r + len(b)] = b
                r += len(b)
            keep = np.any(A != 0, axis=1) | (bb != 0)
            prog.AddLinearEqualityConstraint(A[keep], bb[keep], allz)
            c = np.zeros(len(allz))
            for blk, v in self.cost.items():
                c[offs[blk]:offs[blk + 1]] += v
            prog.AddLinearCost(c, 0.0, allz)
            try:
                res = solver.Solve(prog, None, None)
            except Exception as exc:  # pragma: no cover - solver crash = not certified
                last = f"{solver.solver_id().name()}: {exc}"
                continue
            if res.is_success():
                return res.GetSolution(zs[target_block]), None
            last = f"{solver.solver_id().name()}: {res.get_solution_result()}"
        return None, last


# ==========================================================================================
# the goal: region of attraction of the fixed point's LQR
# ==========================================================================================
def _whiten(S: np.ndarray) -> np.ndarray:
    """T with T' S T = I (z = T w)."""
    L = np.linalg.cholesky(0.5 * (S + S.T))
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
            G = np.moveaxis(G, -1, 1) if G.ndim > 2 else G
        H = 2.0 * np.tensordot(TS, G, axes=([1], [0]))      # order j+1
        if j == 1 and Sdot is not None:
            H = H + T.T @ Sdot @ T
        out.append(_tensor_coeffs(H, D))
    return out


def _input_forms(sys: System, u0: np.ndarray, K: np.ndarray, T: np.ndarray):
    """Per input: (u0_i, a_i = K_i T, |a_i|) with u_i(w) = u0_i - a_i w."""
    A = K @ T
    return [(float(u0[i]), A[i], float(np.linalg.norm(A[i]))) for i in range(sys.m)]


def _linear_poly(c0: float, a: np.ndarray, D: int) -> np.ndarray:
    """Coefficients of c0 + a'w."""
    n = len(a)
    c = np.zeros(len(_space(n, D)))
    c[0] = c0
    c[1:1 + n] = a
    return c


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
    sp = _space(n, D)
    # (w'w)^d (w'w - 1): coefficients of (w'w)^(d+1) and (w'w)^d
    ww = np.zeros(len(sp))
    for i in range(n):
        e = [0] * n; e[i] = 2
        ww[sp[tuple(e)]] = 1.0
    def power(p, k):
        out = np.zeros(len(sp)); out[0] = 1.0
        for _ in range(k):
            out = _times_fixed(p, 2, n, 0, D - 2, D) @ out[: len(_space(n, D - 2))]
        return out
    Vd = power(ww, d)
    Vd1 = power(ww, d + 1)
    sdp = _Sdp()
    rho = sdp.free(1)
    sdp.cost[rho] = np.array([-1.0])
    for vdot, gs, has_origin in regions:
        lam = sdp.free(len(_exponents(n, 0, lam_deg)))
        Mlam = _times_fixed(vdot, D - lam_deg, n, 0, lam_deg, D)
        lo = 1 if has_origin else 0
        Gm, s = _gram_map(n, lo, D // 2, D)
        Q = sdp.gram(s)
        blocks = {rho: -Vd[:, None], lam: Mlam, Q: -Gm}
        for g in gs:
            sdeg = (D - 1) // 2
            sig = sdp.gram(len(_exponents(n, lo, sdeg)))
            blocks[sig] = -_gram_times_fixed(g, 1, n, lo, sdeg, D)
        sdp.equal(blocks, -Vd1)
    z, why = sdp.solve(chain, rho)
    return (None, why) if z is None else (float(z[0]), None)


def sos_goal_rho(sys: System, x0: np.ndarray, u0: np.ndarray, S: np.ndarray, K: np.ndarray,
                 opt) -> float:
    """Largest rho with Vdot < 0 on {0 < V <= rho}, V = xbar' S xbar, for the degree-
    ``sos_taylor_degree`` Taylor model of the (saturated) closed loop about the fixed point."""
    deg = int(getattr(opt, "sos_taylor_degree", 3))
    sat = getattr(opt, "sos_saturation", "regions")
    chain = _chain_cached(getattr(opt, "sos_solver", "auto"))
    lam_deg = int(getattr(opt, "sos_goal_multiplier_degree", deg + 1))
    x0, u0 = np.asarray(x0, float), np.asarray(u0, float)
    K = np.atleast_2d(np.asarray(K, float))
    n = sys.n
    vdeg = deg + 1
    d = max(0, (lam_deg + vdeg - 2) // 2)
    D = 2 * d + 2
    if lam_deg + vdeg > D:
        D += 2
    T = _whiten(S)
    zero = np.zeros(n)
    forms = _input_forms(sys, u0, K, T)
    if any(not (sys.u_min[i] < u0[i] < sys.u_max[i]) for i in range(sys.m)):
        raise SosFailure("goal input is at its limit")

    def vdot(mode):
        F = taylor_closed_loop(sys, x0, u0, K, mode, deg)
        return sum(_vdot_coeffs(F, S, None, zero, T, D))

    v_lin = vdot((0,) * sys.m)
    H = np.zeros((n, n))          # Hessian check: Vdot negative definite at the origin
    for (i, e) in enumerate(_exponents(n, 2, 2)):
        idx = [k for k in range(n) for _ in range(e[k])]
        a, b = idx
        val = v_lin[_space(n, D)[e]]
        if a == b:
            H[a, a] = val
        else:
            H[a, b] = H[b, a] = val / 2
    if np.max(np.linalg.eigvalsh(H)) >= -1e-9:
        raise SosFailure("Vdot of the goal controller is not negative definite at the origin")
    rho0, why = _goal_program(n, [(v_lin, [], True)], d, lam_deg, D, chain)
    if rho0 is None or not rho0 > 0:
        raise SosFailure(f"goal region-of-attraction program failed ({why})")
    # largest level whose ellipsoid stays inside the unsaturated slab
    rho_slab = np.inf
    for i, (ui, a, na) in enumerate(forms):
        if na > 0:
            margin = min(float(sys.u_max[i]) - ui, ui - float(sys.u_min[i]))
            rho_slab = min(rho_slab, (margin / na) ** 2)
    if rho0 <= rho_slab:
        return float(rho0)                  # saturation is never active inside
    if sat == "slab":
        return float(rho_slab)
    # region programs, with the regions that meet a generous ball (radius^2 = rho0)
    R = math.sqrt(rho0) * 1.0001
    regions = []
    for mode in _modes(sys.m, sat):
        gl = _region_constraints(sys, forms, R, mode)
        if gl is None:
            continue
        gs = [_linear_poly(c0, a, 1) for c0, a in gl]
        regions.append((v_lin if mode == (0,) * sys.m else vdot(mode), gs, all(s == 0 for s in mode)))
    rho1, why = _goal_program(n, regions, d, lam_deg, D, chain)
    if rho1 is None or not rho1 > 0:
        return float(rho_slab)            # documented fall-back: the unsaturated slab
    # regions were selected inside the ball of level rho0 >= rho1: the certificate holds
    return float(min(max(rho1, rho_slab), rho0))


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
        self.chain = _chain_cached(getattr(opt, "sos_solver", "auto"))
        self.models: dict[int, _KnotModel] = {}
        n, D = self.n, self.D
        self.Gm, self.s = _gram_map(n, 0, D // 2, D)
        self.sdeg = (D - 2) // 2
        sp = _space(n, D)
        sph = np.zeros(len(sp)); sph[0] = -1.0          # w'w - 1
        for i in range(n):
            e = [0] * n; e[i] = 2
            sph[sp[tuple(e)]] = 1.0
        self.Mlam = _times_fixed(sph, 2, n, 0, self.lam_deg, D)
        self.nlam = len(_exponents(n, 0, self.lam_deg))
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
        sdp = _Sdp()
        gam = sdp.free(1)
        sdp.cost[gam] = np.array([1.0])
        n, D = self.n, self.D
        one = np.zeros(len(_space(n, D))); one[0] = 1.0
        count = 0
        for mode in _modes(self.sys.m, self.sat):
            gl = _region_constraints(self.sys, mdl.forms, r, mode)
            if gl is None:
                continue
            count += 1
            vd = scale @ self._vdot(k, mode)
            lam = sdp.free(self.nlam)
            Q = sdp.gram(self.s)
            blocks = {gam: one[:, None], lam: self.Mlam, Q: -self.Gm}
            for c0, a in gl:
                # g in w at level rho: c0 / r + a' w  (c0, a normalised by |a|; w on the unit sphere)
                g = _linear_poly(c0 / r, a, 1)
                sig = sdp.gram(len(_exponents(n, 0, self.sdeg)))
                blocks[sig] = -_gram_times_fixed(g, 1, n, 0, self.sdeg, D)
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


def sos_rho(sys: System, sol: GridSolution, rho_final: float, opt, rng=None) -> np.ndarray:
    """Funnel levels rho (G,) on the branch grid, rho[-1] = rho_final, certified by SOS programs at
    the sampled times (every ``sos_time_stride``-th grid point) and linear in between."""
    G = len(sol.t)
    if not rho_final > 0:
        raise SosFailure(f"end-set level {rho_final!r} is not positive")
    prog = _FunnelProgram(sys, sol, opt)
    ks = _knots(G, getattr(opt, "sos_time_stride", 4))
    tol = float(getattr(opt, "sos_rel_tol", 0.02))
    steps = int(getattr(opt, "sos_search_steps", 10))
    growth = float(getattr(opt, "growth", 4.0))
    floor = float(getattr(opt, "rho_floor", 1e-6))
    rk = np.empty(len(ks))
    rk[-1] = rho_final
    m_next = prog.max_vdot(ks[-1], rho_final)
    if not np.isfinite(m_next):
        raise SosFailure(f"end set not certified at t={sol.t[-1]:.3f} ({prog.last_reason})")
    for j in range(len(ks) - 2, -1, -1):
        k, k1 = ks[j], ks[j + 1]
        h = sol.t[k1] - sol.t[k]
        r1 = rk[j + 1]
        cap = min(r1 - h * m_next, growth * r1)
        if not cap > floor:
            raise SosFailure(f"Vdot > rhodot at t={sol.t[k1]:.3f} for every rho(t={sol.t[k]:.3f}) "
                             f"(max Vdot on the boundary {m_next:.3g}, rho={r1:.3g})")

        def psi(r):
            mv = prog.max_vdot(k, r)
            return r + h * mv - r1, mv

        hi = cap
        p_hi, m_hi = psi(hi)
        if p_hi <= 0:
            rk[j], m_next = hi, m_hi
            continue
        lo, p_lo, m_lo = 0.0, -r1, None
        side = 0
        for _ in range(steps):
            if hi - lo <= tol * hi and m_lo is not None:
                break
            if np.isfinite(p_hi) and (m_lo is not None or lo == 0.0):
                x = (lo * p_hi - hi * p_lo) / (p_hi - p_lo)
                x = min(max(x, lo + 0.02 * (hi - lo)), hi - 0.02 * (hi - lo))
            else:
                x = 0.5 * (lo + hi) if lo > 0 else 0.25 * hi
            px, mx = psi(x)
            if px <= 0:
                lo, p_lo, m_lo = x, px, mx
                if side == -1:
                    p_hi *= 0.5          # Illinois: keep the stale end from stalling the search
                side = -1
            else:
                hi, p_hi = x, px
                if side == 1 and np.isfinite(p_lo):
                    p_lo *= 0.5
                side = 1
        if m_lo is None:
            # nothing certified yet: geometric shrink down to the floor
            x = hi
            while x > floor:
                x *= 0.1
                px, mx = psi(x)
                if px <= 0:
                    lo, m_lo = x, mx
                    break
        if m_lo is None or not lo > floor:
            raise SosFailure(f"no level certified at t={sol.t[k]:.3f} down to {floor:g} "
                             f"({prog.last_reason or 'Vdot > rhodot'})")
        rk[j], m_next = lo, m_lo
    rho = np.interp(sol.t, sol.t[ks], rk)
    rho[-1] = rho_final
    return rho
