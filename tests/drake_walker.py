"""A walker's controller in pydrake's own CompassGait and Simulator, for the tests that hold our
model and closed loops to Drake's."""
import numpy as np

from lqrtree.interop import drake_compass_gait


def run_in_drake(walker, ctrl, x0, control_dt: float, duration: float):
    """Run ``ctrl(t, x)`` (seeing only our state, at ``control_dt``) on Drake's CompassGait from
    our state ``x0`` for ``duration`` s; returns (our state at the end, the toe's travel [m])."""
    sim, cg_ctx = drake_compass_gait(walker, ctrl, control_dt)
    cg_ctx.SetContinuousState(walker.to_drake_state(np.asarray(x0, float)))
    toe0 = cg_ctx.get_discrete_state(0).get_value()[0]
    sim.AdvanceTo(duration)
    x_end = walker.from_drake_state(cg_ctx.get_continuous_state_vector().CopyToVector())
    return x_end, cg_ctx.get_discrete_state(0).get_value()[0] - toe0


def walks_in_drake(walker, tree, x0, periods: int = 10) -> bool:
    """Drake's own CompassGait (flat ground) and Simulator, the tree's controller at the system's
    control rate seeing only (t, x): no fall and about ``periods`` steps in ``periods`` periods."""
    ctrl = tree.controller()
    ctrl.reset()
    x_end, travel = run_in_drake(walker, ctrl, x0, walker.control_dt, periods * float(tree.goal.funnel.t[-1]))
    steps = travel / tree.goal.gait_step(walker)
    return bool(not walker.fallen(x_end) and walker.hip_height(x_end) > 0.9 and steps >= periods - 1.5)
