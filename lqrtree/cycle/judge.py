"""The goal cycle as a tree, and SPEC's success test for a walker: at least ten strikes without a
fall, the last five steps within 25 % of the gait's length, ending inside the cycle's certified set
(with noise, which keeps any state moving, the last condition is dropped: SPEC §3's noisy test)."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..systems.base import System
from .sets import in_cycle_set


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
    the cycle that best fits it (:func:`in_cycle_set`)."""
    walks = (roll.impacts >= min_steps) & ~roll.fallen
    if min_steps >= 5:
        walks &= gait_like(tree, roll)
    if noisy:
        return walks
    return walks & in_cycle_set(tree, roll.x[:, -1])
