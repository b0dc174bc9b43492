"""The success of states run under a sub-tree's tracking law: the test behind every walker
certificate by rollouts (:mod:`lqrtree.funnels.fitted`; Reist & Tedrake 2010's falsification with
the paper's end condition, the forward simulation F(x, t) ending in the goal's set)."""
from __future__ import annotations

import numpy as np

from ..closedloop.tracking import Tracker


def succeeds(sub, X: np.ndarray, rows: np.ndarray, refine: bool = False) -> np.ndarray:
    """Each state, started on its row of ``sub`` (``refine``: its clock refined along the flow, as
    the policy enters it there) and run under its tracking law without re-look-ups, passes the
    evaluation's success test (states below the ground pass: no funnel claims them)."""
    sys = sub.system
    roll = Tracker(sub).run(X, rows, sub.horizon(), refine=refine)
    return sub.goal.success(sys, roll) | ~sys.admissible(X)
