"""A walker's goal: its hybrid limit cycle, tracked by the cycle's clock.

The goal is one piece that hands over to itself through the heel strike: the gait's grid with the
basin's form and levels (the set branches end in).  Its *core* (S on the same grid, one level) is
the invariant set success is judged by.  SPEC §3's success test for a walker: at least ten strikes
without a fall, the last five steps within 25 % of the gait's length, ending inside the core
(with noise, which keeps any state moving, the last condition is dropped: the noisy test).
"""
from __future__ import annotations

import numpy as np

from ..closedloop.chain import Piece
from ..control import GridSolution
from ..kernels.sets import scan_kernel
from ..trajectory import hermite_rows
from .base import Goal


def step_lengths(system, roll, last: int = 5) -> np.ndarray:
    """(B, last) lengths of each rollout's last ``last`` steps, from the sample just before each
    strike (NaN where it made fewer)."""
    out = np.full((len(roll.x), last), np.nan)
    t0, dt = roll.t[0], roll.t[1] - roll.t[0]
    for b, times in enumerate(roll.impact_times):
        for j, ti in enumerate(times[-last:][::-1]):
            k = min(max(int(np.floor((ti - t0) / dt + 1e-9)), 0), roll.x.shape[1] - 1)
            out[b, last - 1 - j] = system.step_length(roll.x[b, k])
    return out


class CycleGoal(Goal):
    """The time-indexed limit cycle: the goal piece ``funnel`` (the gait's grid, the basin's form)
    with the basin's levels ``rho``, and the certified ``core`` = (S on that grid, level); None
    means the piece's own funnel.  ``cycle``: the gait it was made from (None once loaded).
    ``form``: the basin's own form on each row where it was fitted to rollouts
    (:func:`lqrtree.funnels.fitted.fitted_basin`; the piece's S stays the branches' final cost)."""

    kind = "limit cycle"

    def __init__(self, funnel: GridSolution, rho: np.ndarray, core: tuple[np.ndarray, float] | None,
                 info: dict | None = None, cycle=None, form: np.ndarray | None = None):
        self.funnel = funnel
        self.form = form
        self.rho = np.asarray(rho, float)
        self.core = core
        self.info = dict(info or {})
        self.cycle = cycle
        basin = self.info.get("basin")
        #: the basin promises the core within this many periods of entering it
        self.periods = int(basin["periods"]) if isinstance(basin, dict) and "periods" in basin else 0
        self.period_s = float(self.info.get("period_s", funnel.t[-1] - funnel.t[0]))

    def pieces(self) -> list[Piece]:
        return [Piece(self.funnel, self.rho, 0, next_piece=0, next_index=0, impact=True, form=self.form)]

    def settle_s(self, system) -> float:
        return max(system.settle_s, self.periods * self.period_s)

    def gait_step(self, system) -> float:
        """The gait's step length (at its heel strike)."""
        return float(system.step_length(self.funnel.x0[-1]))

    def gait_like(self, system, roll, last: int = 5, tolerance: float = 0.25) -> np.ndarray:
        """The last ``last`` steps within ``tolerance`` of the gait's step length (SPEC §3)."""
        L = self.gait_step(system)
        steps = step_lengths(system, roll, last)
        return np.all(np.abs(steps - L) <= tolerance * abs(L), axis=1)

    def success(self, system, roll, sigma=0.0, min_steps: int = 10):
        """At least ``min_steps`` heel strikes without a fall, (when ``min_steps`` >= 5) the last
        five steps gait-like, and, without noise, the final state inside the core."""
        walks = (roll.impacts >= min_steps) & ~roll.fallen
        if min_steps >= 5:
            walks &= self.gait_like(system, roll)
        if sigma > 0:
            return walks
        return walks & self.holds(system, roll.x[:, -1])

    def success_test(self, system, sigma):
        return "10 steps, last 5 gait-like, ends in the certified core" if sigma <= 0 else \
            "10 steps without a fall, last 5 gait-like"

    def arrays(self) -> dict:
        return {} if self.core is None else {"goal_core_S": np.asarray(self.core[0], float)}

    def meta(self) -> dict:
        return {} if self.core is None else {"goal_core_level": float(self.core[1])}

    def promises(self, system, X) -> np.ndarray:
        """States from which the goal's certificates promise the success test: the basin's (it
        promises the core within ``periods`` periods, and the core is invariant), or the core's
        where the basin promises nothing."""
        return self.holds(system, X, of="basin" if self.periods > 0 else "core")

    def holds(self, system, X, of="core"):
        """Whether states X lie inside the core (``of="core"``) or the basin (``"basin"``: the
        goal piece's own funnel) at the time of the cycle that best fits each (a fine scan of V,
        then Newton steps along the nominal's velocity: the funnel is thin enough along the flow
        that a millisecond off reads as outside)."""
        sol = self.funnel
        basin_S = sol.S if self.form is None else self.form
        core_S, core_c = self.core if (self.core is not None and of == "core") else (basin_S, None)
        G = len(sol.t)
        h = sol.t[1] - sol.t[0]
        T = sol.t[-1] - sol.t[0]
        rho_piece = self.rho

        def nominal(tau):
            """Nominal state, velocity, S and rho at cycle times tau in [0, 1.1 T] (extended past
            the end along the end velocity: a late strike, tracked as the policy does)."""
            g = np.clip(tau / h, 0, G - 1 - 1e-9)
            i0 = g.astype(int)
            a = g - i0
            x0 = hermite_rows(sol.x0, sol.xd0, i0, i0 + 1, a, h)
            late = np.maximum(tau - T, 0.0)
            x0 = x0 + late[:, None] * sol.xd0[-1]
            xd = (1 - a)[:, None] * sol.xd0[i0] + a[:, None] * sol.xd0[i0 + 1]
            near = np.where(a < 0.5, i0, i0 + 1)
            rho = (1 - a) * rho_piece[i0] + a * rho_piece[i0 + 1] if core_c is None else np.full(len(tau), core_c)
            return x0, xd, core_S[near], rho

        x_end = np.atleast_2d(X)
        wrap = system.wrap
        # a scan of V itself (the core's form is conditioned ~1e5: the Euclidean nearest time can
        # sit where V is far above its least value), then Newton steps, keeping the smaller V
        grid = np.linspace(0, 1.1 * T, 16 * G)
        xg, _, Sg, rg = nominal(grid)
        scan = scan_kernel(system)                 # compiled (None: numpy)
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
