"""The Hermite-Simpson defects of collocation segments and their exact, sparse Jacobian, from the
system's exact A, B (compiled for every model defined through lqrtree.systems.Model:
lqrtree.kernels.jacobians_kernel)."""
from __future__ import annotations

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

from .. import kernels
from ..systems.base import System


class Layout:
    """Index book-keeping of the decision vector z = [X_0, U_0, T_0, X_1, U_1, T_1, ...]."""

    def __init__(self, n: int, m: int, knots: list[int]):
        self.n, self.m, self.knots = n, m, knots
        self.x_idx, self.u_idx, self.T_idx = [], [], []
        off = 0
        for N in knots:
            self.x_idx.append(off + np.arange(N * n).reshape(N, n)); off += N * n
            self.u_idx.append(off + np.arange(N * m).reshape(N, m)); off += N * m
            self.T_idx.append(off); off += 1
        self.size = off

    def unpack(self, z: np.ndarray):
        """Each segment's (X, U, T): views of z (each block is contiguous)."""
        out = []
        for xi, ui, ti, N in zip(self.x_idx, self.u_idx, self.T_idx, self.knots):
            x0, u0 = xi[0, 0], ui[0, 0]
            out.append((z[x0:x0 + N * self.n].reshape(N, self.n), z[u0:u0 + N * self.m].reshape(N, self.m), z[ti]))
        return out


def autodiff_constraint(fun, solve: dict | None = None):
    """Wrap ``fun(z) -> (value, jacobian)`` for MathematicalProgram (floats or AutoDiffXd).

    ``solve``: a dict whose "identity" the caller sets False before each Solve; the first AutoDiff
    call of a solve that brings the identity gradient sets it, and the rest of that solve skip
    the check (a Drake solver builds every call's input gradient alike: the identity, times the
    variable scaling, which does not change within a solve)."""

    def wrapped(z):
        if z.dtype == object:
            val, jac = fun(ExtractValue(z).ravel())
            if solve is None or not solve["identity"]:
                dz = ExtractGradient(z)
                # the solvers hand the binding's variables in with an identity gradient: skip
                # the product then (at 41 knots it was a 80 x 124 x 124 matmul per evaluation)
                if dz.shape != (len(z), len(z)) or not _is_identity(dz):
                    jac = jac @ dz
                elif solve is not None:
                    solve["identity"] = True
            return InitializeAutoDiff(val, jac).ravel()
        return fun(z)[0]

    return wrapped


def _is_identity(a: np.ndarray) -> bool:
    return bool(np.all(a.ravel()[::len(a) + 1] == 1.0)) and np.count_nonzero(a) == len(a)


def model_derivatives(sys: System):
    """``fj(X, U) -> (f, A, B)`` of a batch of knots: compiled for a model's own f and jacobians
    (lqrtree.kernels.jacobians_kernel), else the system's own f and jacobians."""
    fj = kernels.jacobians_kernel(sys)
    if fj is None:
        def fj(X, U):
            return (sys.f(X, U),) + tuple(sys.jacobians(X, U))
    return fj


def segment_defects(sys: System, X, U, T, fj=None):
    """Hermite-Simpson defects of one segment per unit time, (N-1, n), and their Jacobian blocks
    (N-1, n, 2n + 2m + 1): columns x_k, x_k+1, u_k, u_k+1, T (the order of ``defect_pattern``).

    With h = T / (N-1), the midpoint x_c = (x_k + x_k+1)/2 + h/8 (f_k - f_k+1) and
    d = (x_k - x_k+1) / h + (f_k + 4 f_c + f_k+1) / 6:  d d/dx_k = I/h + A_k/6 + A_c/3 + h/12 A_c A_k,
    d d/du_k = B_k/6 + B_c/3 + h/12 A_c B_k; for k+1 the signs of I/h and of the h/12 terms flip;
    d d/dT = A_c (f_k - f_k+1) / (12 (N-1)) - (x_k - x_k+1) / (h T).  The arithmetic around the
    system's f and jacobians is compiled (lqrtree.kernels) where numba is available."""
    if not kernels.available():
        return segment_defects_numpy(sys, X, U, T)
    N, n = X.shape
    m = U.shape[1]
    h = T / (N - 1)
    fj = fj or model_derivatives(sys)
    F, A, B = fj(X, U)
    xc, uc = kernels.hermite_simpson_midpoints(X, U, F, h)
    Fc, Ac, Bc = fj(xc, uc)
    d, J = np.empty((N - 1, n)), np.empty((N - 1, n, 2 * n + 2 * m + 1))
    kernels.hermite_simpson_defects(X, F, A, B, Fc, Ac, Bc, h, T, d, J)
    return d, J


def segment_defects_numpy(sys: System, X, U, T):
    """``segment_defects`` in numpy (where numba is missing)."""
    N, n = X.shape
    m = U.shape[1]
    h = T / (N - 1)
    F = sys.f(X, U)
    A, B = sys.jacobians(X, U)
    dF = F[:-1] - F[1:]
    xc = 0.5 * (X[:-1] + X[1:]) + (h / 8) * dF
    uc = 0.5 * (U[:-1] + U[1:])
    Fc = sys.f(xc, uc)
    Ac, Bc = sys.jacobians(xc, uc)
    dX = X[:-1] - X[1:]
    d = dX / h + (F[:-1] + F[1:] + 4.0 * Fc) / 6
    D = np.concatenate([A[:-1], A[1:], B[:-1], B[1:]], axis=2)       # (N-1, n, 2n + 2m)
    sign, eye = block_constants(n, m)
    J = np.empty((N - 1, n, 2 * n + 2 * m + 1))
    Jd = J[..., :-1]
    np.matmul(Ac, D, out=Jd)
    Jd *= (h / 12) * sign
    Jd += D / 6 + eye / h
    Jd[..., :n] += Ac / 3
    Jd[..., n:2 * n] += Ac / 3
    Jd[..., 2 * n:2 * n + m] += Bc / 3
    Jd[..., 2 * n + m:] += Bc / 3
    J[..., -1] = np.matmul(Ac, dF[..., None])[..., 0] / (12 * (N - 1)) - dX / (h * T)
    return d, J


_BLOCKS: dict = {}


def block_constants(n: int, m: int):
    """The sign of the h/12 terms per column block (+ for knot k, - for k+1) and [I, -I, 0, 0]."""
    if (n, m) not in _BLOCKS:
        sign = np.concatenate([np.ones(n), -np.ones(n), np.ones(m), -np.ones(m)])
        eye = np.hstack([np.eye(n), -np.eye(n), np.zeros((n, 2 * m))])
        _BLOCKS[n, m] = (sign, eye)
    return _BLOCKS[n, m]


def defect_pattern(lay: Layout):
    """Rows and columns of the defects' Jacobian entries, in the order of the blocks of
    ``segment_defects`` segment after segment."""
    n = lay.n
    rows, cols, r = [], [], 0
    for xi, ui, ti, N in zip(lay.x_idx, lay.u_idx, lay.T_idx, lay.knots):
        c = np.concatenate([xi[:-1], xi[1:], ui[:-1], ui[1:], np.full((N - 1, 1), ti)], axis=1)  # (N-1, w)
        rr = r + np.arange((N - 1) * n).reshape(N - 1, n)
        rows.append(np.broadcast_to(rr[:, :, None], (N - 1, n, c.shape[1])).ravel())
        cols.append(np.broadcast_to(c[:, None, :], (N - 1, n, c.shape[1])).ravel())
        r += (N - 1) * n
    return np.concatenate(rows), np.concatenate(cols)
