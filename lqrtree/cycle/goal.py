"""Everything a walker's tree needs of its goal, time-indexed (:func:`goal_cycle`: the gait, Alg. 1,
the core, the basin) or phase-indexed (:func:`transverse_goal`, :mod:`lqrtree.funnels.transverse`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..control import GridSolution
from ..funnels.verifiers import get_verifier
from ..systems.base import System
from .basin import basin_shape, cycle_basin
from .certificates import cycle_funnel
from .gait import GaitOptions, LimitCycle, find_limit_cycle
from .judge import cycle_tree
from .riccati import cycle_shape, periodic_tvlqr


@dataclass
class GoalCycle:
    """The goal of a walker's tree: the gait, its basin funnel (``funnel``, ``rho``; what the
    tree grows from), its certified invariant core (``core`` = (S, level); where success is
    judged) and what was measured on the way (``info``)."""

    system: System
    cycle: LimitCycle
    funnel: GridSolution
    rho: np.ndarray
    core: tuple[np.ndarray, float] | None
    info: dict
    #: phase-indexed goals (:func:`transverse_goal`): the transverse basin the rows stand for
    transverse: object = None

    def tree(self):
        t = cycle_tree(self.system, self.funnel, self.rho, {"goal": self.info}, core=self.core)
        t.transverse = self.transverse
        return t


def goal_cycle(sys: System, gait: GaitOptions | None = None, verifier_options=None, seed: int = 0,
               verifier: str | None = None) -> GoalCycle:
    """Everything the tree needs of its goal: the gait, its controller (Alg. 1), its certified
    core (:func:`cycle_funnel`, then the verifier's own :meth:`~lqrtree.funnels.verifiers.Verifier.cycle_core`:
    with ``verifier="sos"`` also :func:`~.certificates.sos_return_map_level`, the core's level the
    smaller of the two) and its basin (:func:`cycle_basin`)."""
    from ..verification import VerifierOptions
    gait = gait or GaitOptions()
    vo = verifier_options or VerifierOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, info = periodic_tvlqr(sys, cycle, gait)
    shaped = cycle_shape(sys, sol, jump="resync")
    rng = np.random.default_rng([seed, 17])
    rho_core, finfo = cycle_funnel(sys, shaped, vo, rng)
    level = float(rho_core[0])
    level, finfo = get_verifier(verifier or "sampling").cycle_core(sys, sol, shaped.S[0], level, vo, finfo)
    core = (shaped.S, level)
    basin = basin_shape(sys, sol)
    rho, binfo = cycle_basin(sys, basin, core, rng)
    return GoalCycle(sys, cycle, basin, rho, core, {"riccati": info, "funnel": finfo, "basin": binfo,
                                                    **cycle.summary()})


def transverse_goal(sys: System, gait: GaitOptions | None = None, seed: int = 0) -> GoalCycle:
    """The phase-indexed goal (:mod:`lqrtree.funnels.transverse`): the gait, its transverse law and
    certified funnel (the core, where success is judged), the transverse basin certified by
    rollouts into it, and its rows as branches see them (:func:`~lqrtree.funnels.transverse.goal_rows`)."""
    from ..funnels.transverse import gait_funnel, goal_rows, transverse_basin
    gait = gait or GaitOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, rinfo = periodic_tvlqr(sys, cycle, gait)
    rng = np.random.default_rng([seed, 17])
    core = gait_funnel(sys, sol, rng)
    basin = transverse_basin(sys, core, rng)
    fr = core.frame
    S, Sdot, K, rho = goal_rows(sys, basin, rng)
    rows = GridSolution(fr.t, fr.x0, fr.u0, fr.xd0, S, Sdot, K)
    info = {"riccati": rinfo, "funnel": core.info, "basin": basin.info, "funnels": "transverse",
            **cycle.summary(), "period_s": fr.period}
    return GoalCycle(sys, cycle, rows, rho, None, info, transverse=basin)
