"""The acrobot, written as a user adds a system: one :class:`lqrtree.systems.Model`, nothing else.

pydrake's ``AcrobotPlant`` (drake/examples/acrobot): two links on revolute joints, the shoulder
passive and the elbow actuated, state ``x = [theta1, theta2, theta1dot, theta2dot]`` with
theta1 = 0 hanging straight down and theta2 the elbow's angle relative to the first link.
Manipulator equations ``M(q) qdd + bias(q, qd) = B u``, B = [0, 1]:

    I1 = Ic1 + m1 lc1^2,  I2 = Ic2 + m2 lc2^2,  k = m2 l1 lc2
    M  = [[I1 + I2 + m2 l1^2 + 2 k cos(theta2),  I2 + k cos(theta2)],
          [I2 + k cos(theta2),                   I2]]
    bias = [-2 k sin(theta2) thd2 thd1 - k sin(theta2) thd2^2
            + g (m1 lc1 + m2 l1) sin(theta1) + g m2 lc2 sin(theta1 + theta2) + b1 thd1,
            k sin(theta2) thd1^2 + g m2 lc2 sin(theta1 + theta2) + b2 thd2]

(Drake's ``AcrobotPlant::DoCalcTimeDerivatives``; tests/systems/test_acrobot.py holds the model to it.)
The goal is upright, theta1 = pi, theta2 = 0; the elbow torque is limited to +-20 N m (SPEC §2).
Planning defaults, each measured (docs/systems.md): Drake's LQR weights (others change little),
the cart-pole's collocation at 21 knots, certified funnels (``sampling``) with entry by simulation
for the states they do not hold, and samples the tree recovers counted as covered.
"""
from __future__ import annotations

import numpy as np

from lqrtree.systems import Box, Model


class Acrobot(Model):
    """pydrake ``AcrobotPlant``'s defaults; elbow torque +-20 N m; goal upright; region theta1,
    theta2 in [-pi, pi] (wrapped) x rates in [-5, 5] rad/s."""

    name = "acrobot"
    states = ("theta1", "theta2", "theta1dot", "theta2dot")
    inputs = ("tau",)
    wrapped = ("theta1", "theta2")
    parameters = {"m1": 1.0, "m2": 1.0, "l1": 1.0, "lc1": 0.5, "lc2": 1.0, "Ic1": 0.083,
                  "Ic2": 0.33, "b1": 0.1, "b2": 0.1, "gravity": 9.81, "torque_limit": 20.0}
    input_limits = ("torque_limit",)
    nonnegative = ("b1", "b2")
    x_goal, u_goal = (np.pi, 0.0, 0.0, 0.0), (0.0,)
    Q, R = np.diag([10.0, 10.0, 1.0, 1.0]), np.array([[1.0]])
    sample_region = Box(np.array([-np.pi, -np.pi, -5.0, -5.0]), np.array([np.pi, np.pi, 5.0, 5.0]))
    demo_x0 = (0.0, 0.0, 0.0, 0.0)
    default_verifier = "sampling"
    outside_fallback = "simulation"
    build_defaults = {"skip_recovered": True}
    collocation_defaults = dict(knots=21, duration_bounds=(0.5, 4.0), time_weight=10.0, timeout_s=10.0,
                                guess_input_scale=0.1, retries=0, fallback=False,
                                alternative_windings=True, closed_loop_nominal=True)
    phase_planes = ((0, 2), (1, 3))

    def dynamics(self, x, u):
        """qdd = M^-1 (B u - bias), the 2 x 2 inverse by its adjugate."""
        th1, th2, v1, v2 = x
        I1 = self.Ic1 + self.m1 * self.lc1 * self.lc1
        I2 = self.Ic2 + self.m2 * self.lc2 * self.lc2
        k = self.m2 * self.l1 * self.lc2
        c2, s2 = np.cos(th2), np.sin(th2)
        s1, s12 = np.sin(th1), np.sin(th1 + th2)
        m11 = I1 + I2 + self.m2 * self.l1 * self.l1 + 2.0 * k * c2
        m12 = I2 + k * c2
        g = self.gravity
        bias1 = (-2.0 * k * s2 * v2 * v1 - k * s2 * v2 * v2
                 + g * self.m1 * self.lc1 * s1 + g * self.m2 * (self.l1 * s1 + self.lc2 * s12) + self.b1 * v1)
        bias2 = k * s2 * v1 * v1 + g * self.m2 * self.lc2 * s12 + self.b2 * v2
        r1, r2 = -bias1, u[0] - bias2
        det = m11 * I2 - m12 * m12
        return v1, v2, (I2 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    def elbow_and_tip(self, x):
        """(x, z) of the elbow and of the second link's end (its length l2 = 2 lc2, Drake's 2 m)."""
        x = np.asarray(x, dtype=float)
        th1, th12 = x[..., 0], x[..., 0] + x[..., 1]
        elbow = self.l1 * np.stack([np.sin(th1), -np.cos(th1)], axis=-1)
        return elbow, elbow + 2.0 * self.lc2 * np.stack([np.sin(th12), -np.cos(th12)], axis=-1)

    def draw(self, ax, x):
        elbow, tip = self.elbow_and_tip(x)
        ax.plot([0, elbow[0], tip[0]], [0, elbow[1], tip[1]], "k-", lw=3)
        ax.plot(*elbow, "o", color="tab:red", ms=8)
        ax.plot(*tip, "o", color="tab:blue", ms=10)
        span = 1.1 * (self.l1 + 2.0 * self.lc2)
        ax.set_xlim(-span, span)
        ax.set_ylim(-span, span)
        ax.set_aspect("equal")
