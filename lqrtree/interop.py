"""The tree's controller inside Drake's ``Simulator``: a ``LeafSystem`` that samples the plant's
state every ``dt`` and holds the controller's input until the next sample (a zero-order hold, as
a controller on a robot runs), so that a policy can be wired to any Drake plant."""
from __future__ import annotations

import numpy as np


def drake_controller(control, n: int, m: int, dt: float, from_drake=None):
    """A Drake system with input port "x" (the plant's n states) and output port "u" (m inputs):
    every ``dt`` it calls ``control(t, x)`` with ``x = from_drake(state)`` (the plant's state in
    the controller's coordinates; as is by default) and holds the result."""
    from pydrake.systems.framework import LeafSystem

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
