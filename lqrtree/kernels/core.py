"""numba itself (``available``, the ``jit`` decorator that caches on disk), the templates of the
kernels that run a model (:func:`template`, instantiated per model by :mod:`.generate`), and the
first of them: one RK4 step of one state, the batch RK4 step, and a batch of f with its Jacobians
and the reset with its Jacobian (collocation's constraints)."""
from __future__ import annotations

import os

import numpy as np

from .model import f_one, jac_one, reset_jac_one, reset_one   # the model's (stubs here)

try:                                              # pragma: no cover - depends on the install
    if os.environ.get("LQRTREE_NUMBA", "1") == "0":
        raise ImportError("LQRTREE_NUMBA=0")
    import numba
except ImportError:                               # pragma: no cover
    numba = None


def available() -> bool:
    return numba is not None


def jit(**kw):
    """numba.njit(**kw), or the plain function where numba is missing (never called then)."""
    return (lambda fn: fn) if numba is None else numba.njit(cache=True, **kw)


#: the kernels that call a model's functions, in the order a generated module defines them:
#: (function, its jit options, which models get it: "all", "hybrid" or "smooth")
TEMPLATES: list = []


def template(models: str = "all", **jit_kw):
    """Mark a kernel that runs a model: its source is copied, under ``jit(**jit_kw)``, into each
    model's generated module (:mod:`.generate`), where the model's functions (``f_one``, ...,
    :mod:`.generate`'s stubs) are that model's.  numba caches a function only by its file, so a
    kernel specialised to a model must live in a file of its own; this one is never compiled."""
    def mark(fn):
        TEMPLATES.append((fn, jit_kw, models))
        return fn
    return mark


@template(inline="always")
def rk4_one(p, x, u, h, out, k1, k2, k3, k4, y):
    """One RK4 step of one state x into out, the input u held (simulation.rk4_held's arithmetic)."""
    n = x.shape[0]
    f_one(p, x, u, k1)
    for j in range(n):
        y[j] = x[j] + 0.5 * h * k1[j]
    f_one(p, y, u, k2)
    for j in range(n):
        y[j] = x[j] + 0.5 * h * k2[j]
    f_one(p, y, u, k3)
    for j in range(n):
        y[j] = x[j] + h * k3[j]
    f_one(p, y, u, k4)
    for j in range(n):
        out[j] = x[j] + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j])


@template()
def rk4_batch(p, X, U, H):
    """simulation.rk4_held: row i steps by H[i] with the input U[i] held."""
    n = X.shape[1]
    Y = np.empty_like(X)
    k1, k2, k3, k4, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(X.shape[0]):
        rk4_one(p, X[i], U[i], H[i], Y[i], k1, k2, k3, k4, y)
    return Y


# A walker's collocation evaluates f and its Jacobians at every knot and midpoint, and the reset
# with its Jacobian at every strike, some 60 times per solve: numpy's per-call overhead on these
# small arrays was a third of a build's collocation time (cProfile).
@template()
def f_jacobians_batch(p, X, U, F, A, B):
    """f and its Jacobians of the rows of X, U into F (N, n), A (N, n, n), B (N, n, m)."""
    for i in range(X.shape[0]):
        f_one(p, X[i], U[i], F[i])
        jac_one(p, X[i], U[i], A[i], B[i])


@template(models="hybrid")
def reset_and_jacobian(p, x, out, J):
    """The reset of one state into out (n,) and its Jacobian into J (n, n)."""
    reset_one(p, x, out)
    reset_jac_one(p, x, J)
