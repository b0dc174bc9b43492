"""The limit cycle's certified sets as tests on states, at the phase that fits each state best
(no tree, no policy: the success test and the policy's entry by simulation both read them)."""
from __future__ import annotations

import numpy as np

from ..kernels.sets import scan_kernel
from ..trajectory import hermite_rows


def in_cycle_set(tree, X: np.ndarray, of: str = "core") -> np.ndarray:
    """Whether states X lie inside the limit cycle's certified core (``of="core"``) or its basin
    (``"basin"``: the goal piece's own funnel) at the time of the cycle that best fits each (a
    fine scan of V, then Newton steps along the nominal's velocity: the funnel is thin enough
    along the flow that a millisecond off reads as outside)."""
    tv = getattr(tree, "transverse", None)
    if tv is not None:
        # phase-indexed goal: inside its certified funnel at whatever phase the walker has
        return (tv.core if of == "core" else tv).contains(tree.system, X)
    goal = tree.pieces[0]
    sol = goal.sol
    core_S, core_c = tree.core if (tree.core is not None and of == "core") else (sol.S, None)
    G = len(sol.t)
    h = sol.t[1] - sol.t[0]
    T = sol.t[-1] - sol.t[0]

    def nominal(tau):
        """Nominal state, velocity, S and rho at cycle times tau in [0, 1.1 T] (extended past the
        end along the end velocity: a late strike, tracked as the policy does)."""
        g = np.clip(tau / h, 0, G - 1 - 1e-9)
        i0 = g.astype(int)
        a = g - i0
        x0 = hermite_rows(sol.x0, sol.xd0, i0, i0 + 1, a, h)
        late = np.maximum(tau - T, 0.0)
        x0 = x0 + late[:, None] * sol.xd0[-1]
        xd = (1 - a)[:, None] * sol.xd0[i0] + a[:, None] * sol.xd0[i0 + 1]
        near = np.where(a < 0.5, i0, i0 + 1)
        rho = (1 - a) * goal.rho[i0] + a * goal.rho[i0 + 1] if core_c is None else np.full(len(tau), core_c)
        return x0, xd, core_S[near], rho

    x_end = np.atleast_2d(X)
    wrap = tree.system.wrap
    # a scan of V itself (the core's form is conditioned ~1e5: the Euclidean nearest time can sit
    # where V is far above its least value), then Newton steps, keeping the smaller V
    grid = np.linspace(0, 1.1 * T, 16 * G)
    xg, _, Sg, rg = nominal(grid)
    scan = scan_kernel(tree.system)                 # compiled (None: numpy)
    if scan is not None:
        best, V = scan(x_end, xg, Sg, rg)
        tau = grid[best]
    else:
        V = np.empty(len(x_end))
        tau = np.empty(len(x_end))
        for a in range(0, len(x_end), 64):
            d = wrap(x_end[a:a + 64, None, :] - xg[None])
            Vg = np.einsum("bgi,gij,bgj->bg", d, Sg, d) / rg[None]
            best = np.argmin(Vg, axis=1)
            tau[a:a + 64], V[a:a + 64] = grid[best], Vg[np.arange(len(best)), best]
    t_n = tau.copy()
    for _ in range(3):
        x0, xd, S, rho = nominal(t_n)
        d = wrap(x_end - x0)
        t_n = np.clip(t_n + np.einsum("bi,bij,bj->b", xd, S, d) /
                      np.maximum(np.einsum("bi,bij,bj->b", xd, S, xd), 1e-12), 0, 1.1 * T)
    x0, _, S, rho = nominal(t_n)
    d = wrap(x_end - x0)
    V = np.minimum(V, np.einsum("bi,bij,bj->b", d, S, d) / rho)
    return V <= 1.0
