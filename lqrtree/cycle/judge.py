"""The goal cycle as a tree, and SPEC's success test for a walker: at least ten strikes without a
fall, the last five steps within 25 % of the gait's length, ending inside the cycle's certified set
(with noise, which keeps any state moving, the last condition is dropped: SPEC §3's noisy test)."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..systems.base import System


def cycle_tree(sys: System, sol: GridSolution, rho: np.ndarray, meta: dict | None = None,
               core: tuple[np.ndarray, float] | None = None):
    """A tree holding only the goal cycle: one piece that hands over to itself through the impact.
    ``core`` = (S on the piece's grid, level): the invariant set success is judged by (default:
    the piece's own funnel)."""
    from ..tree import Piece, Tree
    return Tree(sys, [Piece(sol, np.asarray(rho, float), 0, next_piece=0, next_index=0, impact=True)],
                dict(meta or {}), core=core)


def step_lengths(sys: System, roll, last: int = 5) -> np.ndarray:
    """(B, last) lengths of each rollout's last ``last`` steps, from the sample just before each
    strike (NaN where it made fewer)."""
    out = np.full((len(roll.x), last), np.nan)
    t0, dt = roll.t[0], roll.t[1] - roll.t[0]
    for b, times in enumerate(roll.impact_times):
        for j, ti in enumerate(times[-last:][::-1]):
            k = min(max(int(np.floor((ti - t0) / dt + 1e-9)), 0), roll.x.shape[1] - 1)
            out[b, last - 1 - j] = sys.step_length(roll.x[b, k])
    return out


def gait_like(tree, roll, last: int = 5, tolerance: float = 0.25) -> np.ndarray:
    """The last ``last`` steps within ``tolerance`` of the gait's step length (SPEC §3)."""
    sys = tree.system
    L = float(sys.step_length(tree.pieces[0].sol.x0[-1]))
    steps = step_lengths(sys, roll, last)
    return np.all(np.abs(steps - L) <= tolerance * abs(L), axis=1)


def cycle_success(tree, roll, min_steps: int = 10, noisy: bool = False) -> np.ndarray:
    """SPEC §3 success for a walker: at least ``min_steps`` heel strikes without a fall, (when
    ``min_steps`` >= 5) the last five steps gait-like (:func:`gait_like`), and, unless ``noisy``,
    the final state inside the limit cycle's invariant funnel (the core, ``tree.core``) at the time of
    the cycle that best fits it (found by a fine scan of V, then Newton steps along the nominal's velocity: the funnel is thin enough
    along the flow that a millisecond off reads as outside)."""
    walks = (roll.impacts >= min_steps) & ~roll.fallen
    if min_steps >= 5:
        walks &= gait_like(tree, roll)
    if noisy:
        return walks
    tv = getattr(tree, "transverse", None)
    if tv is not None:
        # phase-indexed goal: inside its certified funnel at whatever phase the walker has
        return walks & tv.core.contains(tree.system, roll.x[:, -1])
    from ..policy import hermite_rows
    goal = tree.pieces[0]
    sol = goal.sol
    core_S, core_c = tree.core if tree.core is not None else (sol.S, None)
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

    x_end = roll.x[:, -1]
    wrap = tree.system.wrap
    # a scan of V itself (the core's form is conditioned ~1e5: the Euclidean nearest time can sit
    # where V is far above its least value), then Newton steps, keeping the smaller V
    grid = np.linspace(0, 1.1 * T, 16 * G)
    xg, _, Sg, rg = nominal(grid)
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
    inside = V <= 1.0
    return walks & inside
