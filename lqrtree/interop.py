"""A tree's policy inside a pydrake ``Diagram``: :func:`drake_controller`, the public way.

The controller is a ``LeafSystem`` with one input port ``"x"`` (the plant's state) and one output
port ``"u"``: every ``dt`` it samples the state, calls the policy and holds the input until the
next sample (a zero-order hold, as a controller on a robot runs), so that a tree can be wired to
any Drake plant whose state it was built for::

    from pydrake.examples import AcrobotPlant
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    import lqrtree
    from lqrtree.interop import drake_controller

    tree = lqrtree.load("out/acrobot")
    builder = DiagramBuilder()
    plant = builder.AddSystem(AcrobotPlant())
    ctrl = builder.AddSystem(drake_controller(tree))          # the tree's policy at its control_dt
    builder.Connect(plant.get_output_port(0), ctrl.get_input_port(0))
    builder.Connect(ctrl.get_output_port(0), plant.get_input_port(0))
    sim = Simulator(builder.Build())
    sim.get_mutable_context().SetContinuousState([0.1, 0.0, 0.0, 0.0])   # the acrobot's [th1, th2, w1, w2]
    sim.AdvanceTo(10.0)

A plant whose state is ordered or signed otherwise passes ``from_drake`` (pydrake's
``CompassGait`` is [stance, swing, ...]: ``from_drake=CompassGait.from_drake_state``).
"""
from __future__ import annotations

import numpy as np


def drake_controller(policy, n: int | None = None, m: int | None = None, dt: float | None = None,
                     from_drake=None):
    """A Drake system with input port "x" (the plant's n states) and output port "u" (m inputs).

    ``policy``: a :class:`lqrtree.tree.Tree` (its ``controller()``, reset, at its system's
    ``control_dt``; n and m its system's), or any ``control(t, x) -> u`` (a
    :class:`~lqrtree.policy.TreeController`, or a function; then n, m and dt are needed).  Every
    ``dt`` seconds from t = 0 it calls the policy with ``x = from_drake(state)`` (the plant's state
    in the controller's coordinates; as is by default) and holds the result."""
    from pydrake.systems.framework import LeafSystem

    system = getattr(policy, "system", None)
    if system is not None and callable(getattr(policy, "controller", None)):
        control = policy.controller()
        control.reset()
        n = system.n if n is None else n
        m = system.m if m is None else m
        dt = system.control_dt if dt is None else dt
    else:
        control = policy
    if n is None or m is None or dt is None or not dt > 0:
        raise ValueError("drake_controller needs n, m and a positive dt for a policy that is not a tree")

    class _Controller(LeafSystem):
        def __init__(self):
            super().__init__()
            self.x_in = self.DeclareVectorInputPort("x", n)
            held = self.DeclareDiscreteState(m)
            self.DeclarePeriodicDiscreteUpdateEvent(dt, 0.0, self._update)
            self.DeclareStateOutputPort("u", held)

        def _update(self, context, dstate):
            x = self.x_in.Eval(context)
            x = from_drake(x) if from_drake is not None else np.asarray(x)
            dstate.get_mutable_vector().SetFromVector(control(context.get_time(), x))

    return _Controller()


def drake_compass_gait(walker, policy, dt: float | None = None):
    """pydrake's own ``CompassGait`` with ``walker``'s parameters (masses, leg, gravity, slope),
    driven by ``policy`` through :func:`drake_controller` (our state order both ways) in a
    ``Simulator`` at accuracy 1e-8: the independent plant a walker's closed loop is checked on.
    Returns (simulator, the plant's context); set its state with
    ``context.SetContinuousState(walker.to_drake_state(x0))``.  The plant's discrete state 0 is
    its stance toe's distance along the ground (it moves at each strike)."""
    from pydrake.examples import CompassGait
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    b = DiagramBuilder()
    plant = b.AddSystem(CompassGait())
    ctrl = b.AddSystem(drake_controller(policy, walker.n, walker.m, dt, walker.from_drake_state))
    b.Connect(plant.get_output_port(0), ctrl.get_input_port(0))
    b.Connect(ctrl.get_output_port(0), plant.get_input_port(0))
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    ctx.SetAccuracy(1e-8)
    plant_ctx = diagram.GetMutableSubsystemContext(plant, ctx)
    p = plant_ctx.get_mutable_numeric_parameter(0)
    p.set_mass_hip(walker.mass_hip)
    p.set_mass_leg(walker.mass_leg)
    p.set_length_leg(walker.l)
    p.set_center_of_mass_leg(walker.b)
    p.set_gravity(walker.gravity)
    p.set_slope(walker.slope)
    return sim, plant_ctx
