"""The force-limited cart-pole with the parameters of Drake's ``cart_pole.sdf``.

The sdf (``drake/examples/multibody/cart_pole/cart_pole.sdf``) has a 10 kg cart on a frictionless
prismatic joint along world x and a 1 kg point mass on a massless pole of length 0.5 m; neither joint
has damping, limits or friction, and gravity is 9.81 m/s^2.  The pole pin's axis is -y, so its joint
angle (``PolePin_q``) is our theta exactly: theta = 0 hanging down, and the pole's mass sits at
``(x + l sin(theta), -l cos(theta))``.

Equations of motion (Lagrange, as Tedrake's Underactuated Robotics):

    (m_c + m_p) xdd + m_p l cos(th) thdd - m_p l thd^2 sin(th) = f
    m_p l cos(th) xdd + m_p l^2 thdd + m_p g l sin(th)          = 0
"""
from __future__ import annotations

import numpy as np

from .base import Box
from .model import Model


class CartPole(Model):
    """x = [x, theta, xdot, thetadot], theta = 0 hanging down; goal upright at the origin.

    Parameters
    ----------
    force_limit:
        symmetric bound on the cart force, u in [-force_limit, force_limit] N.  Default 100 N
        (about 0.9 g on the 11 kg cart): a swing-up from anywhere in the region fits in 3 s, and
        the pole is still moved only through the cart.
    Q, R:
        LQR weights (also the collocation's integral u'Ru), default Q = diag(0.1, 10, 0.1, 1),
        R = 0.003: the verified funnels' volume depends on them by orders of magnitude.
    sample_region, eval_region:
        boxes over [x, theta, xdot, thetadot]; default [-1, 1] m x [-pi, pi] x [-2, 2] m/s x
        [-4, 4] rad/s for both (theta wrapped).

    Planning defaults (:attr:`collocation_defaults`, :attr:`default_verifier` ``simulation``) and
    the measurements behind each: docs/systems.md.
    """

    name = "cart-pole"
    states = ("x", "theta", "xdot", "thetadot")
    inputs = ("f",)
    wrapped = ("theta",)
    parameters = {"mass_cart": 10.0, "mass_pole": 1.0, "length": 0.5, "gravity": 9.81,
                  "force_limit": 100.0}
    input_limits = ("force_limit",)
    x_goal, u_goal = (0.0, np.pi, 0.0, 0.0), (0.0,)
    Q, R = np.diag([0.1, 10.0, 0.1, 1.0]), np.array([[0.003]])
    sample_region = Box(np.array([-1.0, -np.pi, -2.0, -4.0]), np.array([1.0, np.pi, 2.0, 4.0]))
    default_verifier = "simulation"
    #: the SoS goal program with Drake's degree-4 multiplier takes minutes here (docs/systems.md)
    verifier_defaults = {"sos": {"goal_multiplier_degree": 2}}
    #: hanging at rest, the cart centred: a swing-up (`make demo SYSTEM=cart-pole`)
    demo_x0 = (0.0, 0.0, 0.0, 0.0)
    collocation_defaults = dict(knots=31, duration_bounds=(0.5, 3.0), time_weight=100.0,
                                guess_input_scale=0.1, retries=0, fallback=False,
                                alternative_windings=True, closed_loop_nominal=True)

    def dynamics(self, x, u):
        mc, mp, l, g = self.mass_cart, self.mass_pole, self.length, self.gravity
        th, xd, thd = x[1], x[2], x[3]
        F = u[0]
        s, c = np.sin(th), np.cos(th)
        D = mc + mp * s * s
        xdd = (F + mp * s * (l * thd * thd + g * c)) / D
        thdd = (-F * c - mp * l * thd * thd * c * s - (mc + mp) * g * s) / (l * D)
        return xd, thd, xdd, thdd

    def draw(self, ax, x):
        """Cart (box on a rail) and pole (rod with its point mass) in state x."""
        from matplotlib.patches import Rectangle
        x = np.asarray(x, dtype=float)
        cx = float(x[0])
        w, hgt = 0.3, 0.15
        tip = self.pole_position(x)
        ax.plot([cx - 2.0, cx + 2.0], [-hgt / 2, -hgt / 2], color="0.5", lw=1)
        ax.add_patch(Rectangle((cx - w / 2, -hgt / 2), w, hgt, facecolor="tab:gray", edgecolor="k"))
        ax.plot([cx, tip[0]], [0.0, tip[1]], "k-", lw=3)
        ax.plot(tip[0], tip[1], "o", color="tab:blue", ms=12)
        span = 1.4 * self.length + w
        ax.set_xlim(cx - span, cx + span)
        ax.set_ylim(-span, span)
        ax.set_aspect("equal")

    def pole_position(self, x):
        """Cartesian (x, z) of the pole's point mass, for animation."""
        x = np.asarray(x, dtype=float)
        return np.stack([x[..., 0] + self.length * np.sin(x[..., 1]),
                         -self.length * np.cos(x[..., 1])], axis=-1)

    def energy(self, x):
        """Total mechanical energy (potential zero at the pivot height)."""
        x = np.asarray(x, dtype=float)
        mc, mp, l, g = self.mass_cart, self.mass_pole, self.length, self.gravity
        th, xd, thd = x[..., 1], x[..., 2], x[..., 3]
        vpx = xd + l * thd * np.cos(th)
        vpz = l * thd * np.sin(th)
        return 0.5 * mc * xd**2 + 0.5 * mp * (vpx**2 + vpz**2) - mp * g * l * np.cos(th)
