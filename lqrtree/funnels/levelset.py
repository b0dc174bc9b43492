"""Star-shaped level sets fitted to sampled points by semidefinite programs: the form of a set that
holds the points a closed loop recovers and none that it does not (:func:`fit_level`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram


def quad_rows(P: np.ndarray) -> np.ndarray:
    """Rows a with a . m = p' M p for the upper-triangular entries m of a symmetric M."""
    p = P.shape[1]
    iu, ju = np.triu_indices(p)
    return P[:, iu] * P[:, ju] * np.where(iu == ju, 1.0, 2.0)


# ---- level sets of degree 4: V(xi) = phi(xi)' Q phi(xi), phi = (xi, the degree-2 monomials) ----
def quartic_features(xi: np.ndarray) -> np.ndarray:
    """phi(xi) = (xi_1 .. xi_p, xi_a xi_b for a <= b): V = phi' Q phi is a polynomial of degrees
    2 to 4 whose level sets can bend along a curved manifold (the step's slow family)."""
    xi = np.atleast_2d(xi)
    iu, ju = np.triu_indices(xi.shape[1])
    return np.concatenate([xi, xi[:, iu] * xi[:, ju]], axis=1)


@dataclass
class LevelSet:
    """E = {r d : 0 <= r <= r*(d)}, r*(d) the first radius at which V(r d) = 1 along the unit
    direction d (the star-shaped part of {V <= 1} about the orbit), V = phi' Q phi with phi the
    identity (an ellipsoid) or :func:`quartic_features` (degree 4)."""

    Q: np.ndarray
    degree: int = 2

    def features(self, xi):
        return np.atleast_2d(xi) if self.degree == 2 else quartic_features(xi)

    def V(self, xi: np.ndarray) -> np.ndarray:
        f = self.features(xi)
        return np.einsum("bi,ij,bj->b", f, self.Q, f)

    def radius(self, d: np.ndarray) -> np.ndarray:
        """r*(d) for unit directions d: V(r d) = a r^2 + b r^3 + c r^4, its first root of = 1
        (the quartic's companion matrices' eigenvalues, all directions at once)."""
        d = np.atleast_2d(d)
        p = d.shape[1]
        if self.degree == 2:
            with np.errstate(divide="ignore"):          # d = 0 (the origin): radius inf
                return 1.0 / np.sqrt(np.einsum("bi,ij,bj->b", d, self.Q, d))
        q = quartic_features(d)
        A, Bm, C = self.Q[:p, :p], self.Q[:p, p:], self.Q[p:, p:]
        a = np.einsum("bi,ij,bj->b", d, A, d)
        b = 2 * np.einsum("bi,ij,bj->b", d, Bm, q[:, p:])
        c = np.einsum("bi,ij,bj->b", q[:, p:], C, q[:, p:])
        # c r^4 + b r^3 + a r^2 - 1 = 0: companion matrix of the monic polynomial (c > 0: Q >= floor)
        cc = np.maximum(c, 1e-300)
        comp = np.zeros((len(d), 4, 4))
        comp[:, 0, :] = -np.stack([b / cc, a / cc, np.zeros(len(d)), -1.0 / cc], axis=1)
        comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
        r = np.linalg.eigvals(comp)
        real = (np.abs(r.imag) < 1e-7 * np.maximum(1, np.abs(r.real))) & (r.real > 0)
        out = np.where(real, r.real, np.inf).min(axis=1)
        tiny = c < 1e-14 * np.maximum(a, 1e-300)          # numerically quadratic along d
        out[tiny] = 1.0 / np.sqrt(np.maximum(a[tiny], 1e-300))
        return out

    def contains(self, xi: np.ndarray) -> np.ndarray:
        xi = np.atleast_2d(xi)
        r = np.linalg.norm(xi, axis=1)
        d = xi / np.maximum(r, 1e-300)[:, None]
        return r <= self.radius(d)

    def boundary(self, d: np.ndarray) -> np.ndarray:
        return self.radius(d)[:, None] * np.atleast_2d(d)


def fit_level(good, wgood, bad, radius, degree, reweights=3, solver=None, bad_level: float = 1.05) -> LevelSet:
    """The level set {V <= 1}, V = phi' Q phi (phi: :meth:`LevelSet.features`), that holds no bad
    point (V(b) >= ``bad_level``: a counterexample found on the boundary moves it inward), reaches
    no farther than ``radius`` (Q >= diag(I / radius^2, 0)) and holds as many good points as it
    can: min sum_i w_i V(g_i) / sum w, one SDP per round, the weights w_i / max(V_i, 0.2) of the
    last round (the usual log-heuristic: towards counting the points inside)."""
    p = good.shape[1] if len(good) else bad.shape[1]
    solver = solver or ClarabelSolver()
    if not (np.isfinite(good).all() and np.isfinite(bad).all()):
        raise ValueError("fit_level: the good and bad points must be finite")
    ls = LevelSet(np.eye(1), degree)
    F_good, F_bad = ls.features(good) if len(good) else np.zeros((0, 1)), ls.features(bad) if len(bad) else None
    q = (F_good if len(good) else F_bad).shape[1]
    floor = np.zeros((q, q))
    floor[:p, :p] = np.eye(p) / radius ** 2
    iu = np.triu_indices(q)
    w = wgood.copy()
    Q = floor.copy()
    for _ in range(reweights):
        prog = MathematicalProgram()
        Qv = prog.NewSymmetricContinuousVariables(q, "Q")
        with np.errstate(invalid="ignore"):     # object-array arithmetic reports stale FPU flags
            prog.AddPositiveSemidefiniteConstraint(Qv - floor)
        m = Qv[iu]
        if F_bad is not None and len(F_bad):
            A = quad_rows(F_bad)
            prog.AddLinearConstraint(A, np.full(len(A), bad_level), np.full(len(A), np.inf), m)
        c = w @ quad_rows(F_good) / max(w.sum(), 1e-12) if len(good) else quad_rows(np.eye(q)).sum(axis=0)
        prog.AddLinearCost(c, 0.0, m)
        res = solver.Solve(prog)
        if not res.is_success():
            raise RuntimeError(f"a level set's SDP failed ({res.get_solution_result()})")
        Q = np.asarray(res.GetSolution(Qv), float)
        Q = 0.5 * (Q + Q.T)
        if len(good):
            w = wgood / np.maximum(np.einsum("bi,ij,bj->b", F_good, Q, F_good), 0.2)
    return LevelSet(Q, degree)
