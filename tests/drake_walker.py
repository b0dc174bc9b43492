"""A walker's controller in pydrake's own CompassGait (flat ground) and Simulator, for the tests
that hold our model and closed loops to Drake's."""
import numpy as np


def run_in_drake(walker, ctrl, x0, control_dt: float, duration: float):
    """Run ``ctrl(t, x)`` (seeing only our state, at ``control_dt``) on Drake's CompassGait from
    our state ``x0`` for ``duration`` s; returns (our state at the end, the toe's travel [m])."""
    from pydrake.examples import CompassGait as DrakeCG
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from lqrtree.interop import drake_controller

    b = DiagramBuilder()
    cg = b.AddSystem(DrakeCG())
    pol = b.AddSystem(drake_controller(ctrl, 4, 1, control_dt, walker.from_drake_state))
    b.Connect(cg.get_output_port(0), pol.get_input_port(0))
    b.Connect(pol.get_output_port(0), cg.get_input_port(0))
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    cg_ctx = diagram.GetMutableSubsystemContext(cg, ctx)
    params = cg_ctx.get_mutable_numeric_parameter(0)
    params.set_slope(0.0)
    params.set_gravity(9.8)
    cg_ctx.SetContinuousState(walker.to_drake_state(np.asarray(x0, float)))
    ctx.SetAccuracy(1e-8)
    toe0 = cg_ctx.get_discrete_state(0).get_value()[0]
    sim.AdvanceTo(duration)
    x_end = walker.from_drake_state(cg_ctx.get_continuous_state_vector().CopyToVector())
    return x_end, cg_ctx.get_discrete_state(0).get_value()[0] - toe0
