"""A walker's goal indexed by phase (docs/transverse.md): the cycle's transverse basin and its
certified transverse funnel (:mod:`lqrtree.funnels.transverse`), with the basin's rows as
time-indexed branches see them.  Loops on the goal's piece follow the transverse law at their own
phase (:class:`lqrtree.closedloop.tracking.Tracker`); success is judged in the certified funnel."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..funnels.transverse import TransverseBasin, basin_arrays, basin_info
from .cycle import CycleGoal


class TransverseGoal(CycleGoal):
    """The rows ``funnel``/``rho`` of the basin (:func:`lqrtree.funnels.transverse.goal_rows`)
    and the ``transverse`` basin itself, whose core is the certified set."""

    def __init__(self, funnel: GridSolution, rho: np.ndarray, transverse: TransverseBasin,
                 info: dict | None = None, cycle=None):
        super().__init__(funnel, rho, None, info, cycle)
        self.transverse = transverse

    def holds(self, system, X, of="core"):
        """Inside the certified funnel (``"core"``) or the basin at whatever phase the walker has."""
        tv = self.transverse
        return (tv.core if of == "core" else tv).contains(system, X)

    claims_beyond_rows = True

    def claims(self, system, X):
        """The basin at whatever phase the walker has (its rows stand for it only near each row's
        phase)."""
        return self.transverse.contains(system, X)

    def arrays(self) -> dict:
        return basin_arrays(self.transverse)

    def meta(self) -> dict:
        return {"goal_transverse": basin_info(self.transverse)}
