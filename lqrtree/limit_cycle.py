"""The walker's goal (kept as one import path): the modules of :mod:`lqrtree.cycle` by concept."""
from .cycle.basin import basin_shape, basin_trials, cycle_basin
from .cycle.certificates import (cycle_funnel, return_map, return_map_ok, return_map_taylor,
                                 sos_return_map_level)
from .cycle.gait import GaitOptions, LimitCycle, find_limit_cycle
from .cycle.goal import GoalCycle, goal_cycle, transverse_goal
from .cycle.judge import cycle_success, cycle_tree
from .cycle.riccati import cycle_shape, periodic_tvlqr

__all__ = ["GaitOptions", "GoalCycle", "LimitCycle", "basin_shape", "basin_trials", "cycle_basin",
           "cycle_funnel", "cycle_shape", "cycle_success", "cycle_tree", "find_limit_cycle", "goal_cycle",
           "periodic_tvlqr", "return_map", "return_map_ok", "return_map_taylor", "sos_return_map_level",
           "transverse_goal"]
