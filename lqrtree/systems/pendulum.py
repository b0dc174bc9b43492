"""The torque-limited simple pendulum (pydrake ``PendulumPlant`` parameters)."""
from __future__ import annotations

import numpy as np

from .base import Box
from .model import Model


class Pendulum(Model):
    """x = [theta, thetadot], theta = 0 hanging down; goal upright (theta = pi).

    ml^2 thetaddot = u - b thetadot - m g l sin(theta)   (as pydrake's PendulumPlant).

    Q, R default diag(10, 1) and [[15]]; sample_region and eval_region default the box
    [-pi, pi] x [-5, 5] (theta wrapped).

    Planning defaults (:attr:`collocation_defaults`): no IPOPT fall-back after SNOPT's two tries
    (it rescued few solves at a large cost: docs/systems.md).
    """

    name = "pendulum"
    states = ("theta", "thetadot")
    inputs = ("tau",)
    wrapped = ("theta",)
    parameters = {"mass": 1.0, "length": 0.5, "damping": 0.1, "gravity": 9.81, "torque_limit": 3.0}
    input_limits = ("torque_limit",)
    nonnegative = ("damping",)
    x_goal, u_goal = (np.pi, 0.0), (0.0,)
    Q, R = np.diag([10.0, 1.0]), np.array([[15.0]])
    sample_region = Box(np.array([-np.pi, -5.0]), np.array([np.pi, 5.0]))
    collocation_defaults = dict(fallback=False)
    demo_x0 = (0.1, 0.0)

    def dynamics(self, x, u):
        th, thd = x
        ml2 = self.mass * self.length**2
        thdd = (u[0] - self.damping * thd - self.mass * self.gravity * self.length * np.sin(th)) / ml2
        return thd, thdd

    def draw(self, ax, x):
        tip = self.length * np.array([np.sin(x[0]), -np.cos(x[0])])
        ax.plot([0, tip[0]], [0, tip[1]], "k-", lw=3)
        ax.plot(*tip, "o", color="tab:blue", ms=14)
        ax.set_xlim(-1.3 * self.length, 1.3 * self.length)
        ax.set_ylim(-1.3 * self.length, 1.3 * self.length)
        ax.set_aspect("equal")
