"""A walker's goal certified on its post-impact section (``--goal-funnel sections``; issue 22).

The gait and its time-indexed controller are :class:`~lqrtree.goal.cycle.CycleGoal`'s; its
certified set is E_0 (:mod:`lqrtree.funnels.poincare`): a set of post-impact states that one step
of the closed loop maps into lam E_0, certified on sampled states with a scenario bound.  The
goal's funnel is the exact preimage of E_0: the states whose loop, entered as the policy enters a
state on the goal (its look-up among the goal's rows, the clock refined along the flow), brings
a post-impact state into E_0 within ``within`` strikes without a fall, decided by one rollout of
the model (at most ``within`` steps).  By induction such a loop walks for ever, every step after
the first ``within`` gait-like.  The goal's rows keep the basin's form and levels, which branches
end in, as for the time-indexed goal.
"""
from __future__ import annotations

import numpy as np

from ..closedloop.chain import Chain
from ..control import GridSolution
from ..funnels.levelset import LevelSet
from ..funnels.poincare import GuardSection, PostImpactSet
from .cycle import CycleGoal


class SectionGoal(CycleGoal):
    """The time-indexed gait with E_0 (``post_impact``) as its certified set and its preimage
    within ``within`` strikes as its funnel (see the module's docstring)."""

    def __init__(self, system, funnel: GridSolution, rho: np.ndarray, post_impact: LevelSet,
                 D: np.ndarray, W: np.ndarray, within: int = 2, info: dict | None = None, cycle=None):
        super().__init__(funnel, rho, None, info, cycle)
        self.within = int(within)
        # the goal's rows alone (no goal object: the section's walks re-enter by the rows)
        section = GuardSection(Chain(system, self.pieces()), np.asarray(D, float), np.asarray(W, float))
        #: E_0, the certified set on the guard section
        self.certified = PostImpactSet(section, post_impact, self.info.get("sections", {}))

    def reaches(self, system, X: np.ndarray, clock) -> np.ndarray:
        """Whether loops from states X at the goal's clocks ``clock`` bring a post-impact state
        into E_0 at one of their next ``within`` strikes (without a fall before)."""
        E0 = self.certified
        cs = E0.section
        X = np.atleast_2d(np.asarray(X, float))
        out = np.zeros(len(X), bool)
        idx = np.arange(len(X))
        clk = np.broadcast_to(np.asarray(clock, float), (len(X),)).copy()
        for _ in range(self.within):
            if not len(idx):
                break
            pre, ok, _ = cs.walk(X, clk)
            idx, post = idx[ok], system.reset(pre[ok])
            hit = E0.contains(post)
            out[idx[hit]] = True
            idx, X, clk = idx[~hit], post[~hit], np.zeros((~hit).sum())
        return out

    def preimage(self, system, X: np.ndarray) -> np.ndarray:
        """States X in the goal's funnel: admissible, and their loop, entered as the policy enters
        a state on the goal, reaches E_0 within ``within`` strikes."""
        X = np.atleast_2d(np.asarray(X, float))
        adm = system.admissible(X)
        out = np.zeros(len(X), bool)
        if adm.any():
            out[adm] = self.reaches(system, X[adm], self.certified.section.entry_clock(X[adm]))
        return out

    def holds(self, system, X, of="core"):
        """``"core"``: the certified funnel (E_0's preimage); ``"basin"``: it or the rows' basin."""
        inside = self.preimage(system, X)
        return inside if of == "core" else inside | super().holds(system, X, "basin")

    def promises(self, system, X) -> np.ndarray:
        # E_0's preimage is certified; the rows' basin promises the clock goal's core, not E_0
        return self.preimage(system, X)

    claims_beyond_rows = True

    def claims(self, system, X):
        return self.preimage(system, X)

    def success_test(self, system, sigma):
        return ("10 steps, last 5 gait-like, ends in the certified funnel (E_0's preimage)" if sigma <= 0
                else "10 steps without a fall, last 5 gait-like")

    def arrays(self) -> dict:
        ls, cs = self.certified.level_set, self.certified.section
        return {"sec_Q": np.asarray(ls.Q, float), "sec_D": cs.D, "sec_W": cs.W,
                "sec_shape": np.array([float(ls.degree), float(self.within)])}

    @classmethod
    def from_arrays(cls, system, funnel: GridSolution, rho: np.ndarray, data: dict, info: dict) -> "SectionGoal":
        """The inverse of :meth:`arrays`, from float arrays of finite values (a tree file's reader
        checks those, :func:`lqrtree.treefile.floats`): shapes and the set checked here, a
        ValueError naming what is wrong."""
        n = funnel.x0.shape[1]
        shape, D, W, Q = (np.asarray(data[k], float) for k in ("sec_shape", "sec_D", "sec_W", "sec_Q"))
        if shape.shape != (2,) or shape[0] not in (2, 4) or not 1 <= shape[1] <= 4:
            raise ValueError("the goal's section set has a bad shape record")
        q = n - 1 if shape[0] == 2 else (n - 1) + (n - 1) * n // 2
        for name, a, want in (("sec_D", D, (n,)), ("sec_W", W, (n, n - 1)), ("sec_Q", Q, (q, q))):
            if a.shape != want:
                raise ValueError(f"array {name!r} is malformed")
        if np.any(D <= 0) or np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) <= 0:
            raise ValueError("the goal's section set is not a bounded set")
        return cls(system, funnel, rho, LevelSet(Q, int(shape[0])), D, W, int(shape[1]), info)
