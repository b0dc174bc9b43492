"""The actuated compass-gait walker (hybrid), matching pydrake's ``examples.CompassGait``.

State, in the paper's order, ``x = [th_sw, th_st, thd_sw, thd_st]`` (swing leg, stance leg).
Angles are absolute, measured from the world vertical, each being the angle of the leg's
foot-to-hip vector, positive clockwise when looking with +x to the right and +z up, i.e. positive
puts the hip ahead (+x) of that leg's foot.  These are exactly the signs of pydrake's
``CompassGait`` (whose continuous state is ordered ``[stance, swing, stancedot, swingdot]``):

    hip       = toe_stance + l (sin th_st, cos th_st)
    foot_swing = hip       - l (sin th_sw, cos th_sw)

The walker walks towards +x: during a step th_st goes from negative to positive and the swing
leg swings ahead, th_sw < 0.  Drake's ``FootCollision`` witness is
``max(2 slope - th_st - th_sw, th_sw - th_st)``; here the guard is its smooth part,

    guard(x) = 2 slope - th_st - th_sw        (= -(th_sw + th_st) on flat ground),

(positive while the swing foot, in front, is above the ground) and the ``th_sw - th_st`` part
becomes :meth:`CompassGait.guard_active` (``th_sw < th_st``: the swing leg is in front), which
excludes the inevitable mid-stance foot scuff of equal-length legs (legs together) and the
trailing foot behind the hip.

Continuous dynamics ``M(q) qdd + C(q, qd) qd + G(q) = B u`` with ``q = [th_sw, th_st]``:

    M = [[m b^2,            -m l b cos(th_st - th_sw)],
         [-m l b cos(.),    m_h l^2 + m (l^2 + a^2)]]
    C qd = [ m l b sin(th_st - th_sw) thd_st^2,
            -m l b sin(th_st - th_sw) thd_sw^2]
    G = [ m b g sin(th_sw), -(m_h l + m (a + l)) g sin(th_st)]
    B = [+1, -1]

The paper prints C21 = +m l b sin(th_2 - th_1) thd_1; a Lagrangian derivation (and Drake's
``DynamicsBiasTerm``) give the minus sign used here.  Here a = l - b is the distance from the foot
to the leg's point mass and b the distance from the hip to it (Drake's ``center_of_mass_leg``).

Collision (plastic impact at the swing toe, the old stance toe lifting off): the angles swap and
the rates follow from conservation of angular momentum of the whole walker about the new stance
toe and of the old stance (new swing) leg about the hip, ``T+ [thd_sw+, thd_st+] = T- [thd_sw-,
thd_st-]`` with ``c = cos(th_sw - th_st)`` (valid for any angles, as Drake's floating-base
projection, to which it is algebraically identical):

    T+ = [[m b (b - l c), m l (l - b c) + m a^2 + m_h l^2],
          [m b^2,         -m b l c]]
    T- = [[-m a b, -m a b + (m_h l^2 + 2 m l a) c],
          [0,      -m a b]]
"""
from __future__ import annotations

import numpy as np

from .base import Tube
from .model import Model

#: permutation between our order [sw, st, swd, std] and Drake's [st, sw, std, swd] (self-inverse)
_DRAKE_PERM = np.array([1, 0, 3, 2])


class CompassGait(Model):
    """Hybrid compass-gait walker on a (default flat) slope; goal: its walking limit cycle.

    Parameters
    ----------
    mass_hip, mass_leg, a, b, gravity, slope:
        the paper's m_h = 10 kg, m = 5 kg, a = b = 0.5 m (leg length l = a + b = 1 m),
        g = 9.8 m/s^2, slope 0 rad (flat ground; positive slope = downhill towards +x as Drake).
    torque_limit:
        hip torque bound, u in [-torque_limit, torque_limit] N m (default 20 N m).
    Q, R:
        TVLQR weights (defaults diag(10, 10, 1, 1) and [[15]], the paper's).
    sample_region, eval_region:
        default: every state within 0.2 rad and 1.5 rad/s, coordinate by coordinate, of the
        gait (a :class:`Tube` around :attr:`CYCLE_POINTS`: 36 % of the gait's bounding box grown by
        the same margins, which was the region before; its corners, e.g. both legs leaning far
        back while the walker falls backwards, are no perturbation of walking); only admissible
        states (swing foot not below the ground in front) are drawn.
    """

    name = "compass-gait"
    states = ("theta_swing", "theta_stance", "thetadot_swing", "thetadot_stance")
    inputs = ("tau_hip",)
    parameters = {"mass_hip": 10.0, "mass_leg": 5.0, "a": 0.5, "b": 0.5, "gravity": 9.8,
                  "slope": 0.0, "torque_limit": 20.0}
    input_limits = ("torque_limit",)
    signed = ("slope",)
    Q, R = np.diag([10.0, 10.0, 1.0, 1.0]), np.array([[15.0]])
    guard_direction = -1
    phase_planes = ((0, 2), (1, 3))
    #: 1 kHz: the funnels around the gait are thin in the stance angle, and a longer hold moves
    #: states across them at heel strike (docs/systems.md)
    control_dt = 0.001
    #: bounding box of the default gait (lqrtree.goal.gait.GaitOptions: 0.35 m at 0.4 m/s),
    #: [sw, st, swd, std]; the documented regions are this box grown by REGION_MARGIN (SPEC §2:
    #: every state within 0.2 rad and 1.5 rad/s of the cycle).  A test keeps it in step.
    CYCLE_BOX = (np.array([-0.75, -0.18, -2.65, 0.05]), np.array([0.18, 0.18, 3.70, 1.20]))
    #: 41 states evenly spaced in time along that gait, heel strike to heel strike (a test keeps
    #: them on it): the regions are the states within REGION_MARGIN of the polyline through them
    CYCLE_POINTS = np.array([
        (0.1759, -0.1759, 0.2567, 0.7403), (0.1783, -0.1605, -0.0453, 0.6650),
        (0.1738, -0.1468, -0.3607, 0.5920), (0.1625, -0.1346, -0.6695, 0.5225),
        (0.1446, -0.1239, -0.9680, 0.4564), (0.1203, -0.1146, -1.2535, 0.3938),
        (0.0899, -0.1067, -1.5223, 0.3350), (0.0538, -0.0999, -1.7705, 0.2805),
        (0.0126, -0.0944, -1.9938, 0.2311), (-0.0332, -0.0898, -2.1874, 0.1876),
        (-0.0829, -0.0861, -2.3471, 0.1508), (-0.1356, -0.0831, -2.4690, 0.1215),
        (-0.1906, -0.0807, -2.5500, 0.1002), (-0.2469, -0.0787, -2.5887, 0.0872),
        (-0.3035, -0.0768, -2.5848, 0.0822), (-0.3596, -0.0750, -2.5396, 0.0846),
        (-0.4143, -0.0731, -2.4553, 0.0936), (-0.4668, -0.0709, -2.3354, 0.1080),
        (-0.5163, -0.0683, -2.1835, 0.1268), (-0.5621, -0.0653, -2.0035, 0.1488),
        (-0.6038, -0.0618, -1.7991, 0.1731), (-0.6407, -0.0577, -1.5740, 0.1990),
        (-0.6725, -0.0531, -1.3310, 0.2258), (-0.6988, -0.0479, -1.0730, 0.2533),
        (-0.7193, -0.0420, -0.8021, 0.2814), (-0.7338, -0.0355, -0.5206, 0.3104),
        (-0.7420, -0.0284, -0.2302, 0.3405), (-0.7438, -0.0206, 0.0674, 0.3721),
        (-0.7391, -0.0121, 0.3706, 0.4058), (-0.7276, -0.0029, 0.6778, 0.4423),
        (-0.7094, 0.0072, 0.9875, 0.4821), (-0.6844, 0.0183, 1.2977, 0.5260),
        (-0.6526, 0.0303, 1.6065, 0.5745), (-0.6141, 0.0434, 1.9115, 0.6280),
        (-0.5690, 0.0578, 2.2101, 0.6868), (-0.5175, 0.0735, 2.4990, 0.7510),
        (-0.4598, 0.0907, 2.7743, 0.8203), (-0.3963, 0.1094, 3.0316, 0.8944),
        (-0.3273, 0.1299, 3.2659, 0.9722), (-0.2536, 0.1520, 3.4702, 1.0527),
        (-0.1759, 0.1759, 3.6236, 1.1332),
    ])
    REGION_MARGIN = np.array([0.2, 0.2, 1.5, 1.5])
    #: guard_active as a half-space: th_st - th_sw > 0
    guard_active_normal = np.array([-1.0, 1.0, 0.0, 0.0])
    collocation_defaults = {"knots": 15, "duration_bounds": (0.02, 1.5), "timeout_s": 10.0,
                            "retries": 0, "fallback": False, "major_iterations": 200,
                            "state_bounds": ((-1.3, -1.3, -15.0, -15.0), (1.3, 1.3, 15.0, 15.0))}
    eval_horizon_s = 9.5
    #: from states in no funnel, the first of the 256 nearest candidates whose rollout on the model
    #: walks into the gait's basin, else the nearest (least V/rho; docs/systems.md)
    outside_fallback = "simulation"
    #: funnels fitted to the controllers' rollouts, certified by them (docs/walker.md: at the paper's
    #: success they hold five times the share of the region its S-shaped funnels hold)
    default_verifier = "simulation"
    default_funnels = "fitted"
    #: the gait's post-impact state with its velocities pushed (+0.34, +0.06) rad/s (`make demo`)
    demo_x0 = (0.1759, -0.1759, 0.6, 0.8)

    sample_region = Tube(CYCLE_BOX[0] - REGION_MARGIN, CYCLE_BOX[1] + REGION_MARGIN,
                         points=CYCLE_POINTS, margin=REGION_MARGIN)

    def check(self):
        self.l = self.a + self.b
        if not (np.isfinite(self.slope) and abs(self.slope) < np.pi / 2):
            raise ValueError(f"slope must be a number of radians in (-pi/2, pi/2), got {self.slope!r}")

    # ---- the model: its definitions (lqrtree.systems.model derives f, the Jacobians, guard,
    # reset and their compiled kernels from them) --------------------------------------------
    def inertias(self, c):
        """M(q)'s entries I1 = M11, I2 = M22, M12 = M21 (c = cos(th_st - th_sw)) and m l b."""
        m, mh, a, b, l = self.mass_leg, self.mass_hip, self.a, self.b, self.a + self.b
        mlb = m * l * b
        return m * b * b, mh * l * l + m * (l * l + a * a), -mlb * c, mlb

    def dynamics(self, x, u):
        """M^-1 (B u - C qd - G) by the adjugate of the 2 x 2 M."""
        m, a, b, g = self.mass_leg, self.a, self.b, self.gravity
        mh, l = self.mass_hip, self.a + self.b
        q1, q2, v1, v2 = x
        s, c = np.sin(q2 - q1), np.cos(q2 - q1)
        I1, I2, M12, mlb = self.inertias(c)
        K = mh * l + m * (a + l)
        D = I1 * I2 - M12 * M12
        r1 = u[0] - mlb * v2 * v2 * s - m * b * g * np.sin(q1)
        r2 = -u[0] + mlb * v1 * v1 * s + K * g * np.sin(q2)
        return v1, v2, (I2 * r1 - M12 * r2) / D, (-M12 * r1 + I1 * r2) / D

    def impact_guard(self, x):
        """Swing-foot clearance angle (Drake's collision term); zero at heel strike."""
        return 2.0 * self.slope - x[1] - x[0]

    def impact_active(self, x):
        """Only a swing leg in front (th_sw < th_st) strikes; this excludes the foot scuff."""
        return x[0] < x[1]

    def impact_reset(self, x):
        """Heel strike: the legs' angles swap, the rates are W (T+)^-1 T- of the rates before,
        with c = cos(th_sw - th_st) (the module's docstring), the 2 x 2 inverse by its adjugate."""
        m, mh, a, b, l = self.mass_leg, self.mass_hip, self.a, self.b, self.a + self.b
        sw, st, v0, v1 = x
        c = np.cos(sw - st)
        tp00, tp01 = m * b * (b - l * c), m * l * (l - b * c) + m * a * a + mh * l * l
        tp10, tp11 = m * b * b, -m * b * l * c
        tm00, tm01 = -m * a * b, -m * a * b + (mh * l * l + 2 * m * l * a) * c
        tm10, tm11 = 0.0, -m * a * b
        det = tp00 * tp11 - tp01 * tp10
        i00, i01, i10, i11 = tp11 / det, -tp01 / det, -tp10 / det, tp00 / det
        w00, w01 = i00 * tm00 + i01 * tm10, i00 * tm01 + i01 * tm11
        w10, w11 = i10 * tm00 + i11 * tm10, i10 * tm01 + i11 * tm11
        return st, sw, w00 * v0 + w01 * v1, w10 * v0 + w11 * v1

    def fall(self, x):
        """A leg past horizontal relative to the ground (|th - slope| >= pi/2): the hip is at or
        below ground level (stance) or the swing leg has flailed out; or the swing foot below the
        ground in front (th_sw < th_st, guard < 0) after a step: legs that cross with the foot
        already below the ground (a start in the scuff zone) pass the guard without a sign change,
        where Drake's collision witness fires a strike; no such loop is walking."""
        return ((abs(x[0] - self.slope) >= np.pi / 2) | (abs(x[1] - self.slope) >= np.pi / 2)
                | ((x[0] < x[1]) & (2.0 * self.slope - x[1] - x[0] < 0)))

    def impact_seen(self, x_prev, x):
        """From a state stream alone: the legs' angles swapped between two samples (the angles
        are continuous except at heel strike, where they trade places), from swing leg in front
        (th_sw < th_st, the strike's side of the guard) to swing leg behind.  Legs passing each
        other at mid-stance, each moving by about as much as the other, also read as a swap, but
        from behind to in front (without the direction test such states "strike" and fall:
        docs/systems.md)."""
        same = abs(x[0] - x_prev[0]) + abs(x[1] - x_prev[1])
        swapped = abs(x[0] - x_prev[1]) + abs(x[1] - x_prev[0])
        return (swapped < 0.5 * same) & (x_prev[0] < x_prev[1]) & (x[0] > x[1])

    def admissible(self, x):
        """The swing foot is not below the ground in front of the walker (past the guard)."""
        return ~(self.guard_active(x) & (self.guard(x) < 0))

    def mass_matrix(self, x):
        """M(q), shape (..., 2, 2), order [swing, stance]."""
        x = np.asarray(x, dtype=float)
        I1, I2, M12, _ = self.inertias(np.cos(x[..., 1] - x[..., 0]))
        M = np.empty(x.shape[:-1] + (2, 2))
        M[..., 0, 0], M[..., 1, 1] = I1, I2
        M[..., 0, 1] = M[..., 1, 0] = M12
        return M

    def kinetic_energy(self, x):
        """Kinetic energy with the stance toe at rest (as Drake's CalcKineticEnergy)."""
        x = np.asarray(x, dtype=float)
        v = x[..., 2:]
        return 0.5 * np.einsum("...i,...ij,...j->...", v, self.mass_matrix(x), v)

    def potential_energy(self, x):
        """Potential energy relative to the stance toe (Drake's, with its toe position at 0)."""
        x = np.asarray(x, dtype=float)
        m, mh, a, b, l, g = self.mass_leg, self.mass_hip, self.a, self.b, self.l, self.gravity
        sw, st = x[..., 0], x[..., 1]
        y_hip = l * np.cos(st)
        return m * g * a * np.cos(st) + mh * g * y_hip + m * g * (y_hip - b * np.cos(sw))

    # ---- geometry and Drake interop -----------------------------------------------------------
    def hip_height(self, x):
        """Hip height above the stance toe along world z."""
        x = np.asarray(x, dtype=float)
        return self.l * np.cos(x[..., 1])

    def hip_position(self, x):
        """Hip (x, z) relative to the stance toe."""
        x = np.asarray(x, dtype=float)
        return self.l * np.stack([np.sin(x[..., 1]), np.cos(x[..., 1])], axis=-1)

    def foot_positions(self, x):
        """Swing toe (x, z) relative to the stance toe, world axes; +x is forward."""
        x = np.asarray(x, dtype=float)
        sw, st = x[..., 0], x[..., 1]
        return self.l * np.stack([np.sin(st) - np.sin(sw), np.cos(st) - np.cos(sw)], axis=-1)

    def step_length(self, x):
        """Forward distance from the stance toe to the swing toe (the step at heel strike)."""
        return self.foot_positions(x)[..., 0]

    def step_length_gradient(self, x):
        x = np.asarray(x, dtype=float)
        g = np.zeros(x.shape)
        g[..., 0] = -self.l * np.cos(x[..., 0])
        g[..., 1] = self.l * np.cos(x[..., 1])
        return g

    def draw(self, ax, x):
        """Stick figure: stance leg (blue), swing leg (red), hip mass, ground."""
        hip = self.hip_position(x)
        foot = self.foot_positions(x)
        ax.plot([-1.5, 1.5], [0, 0], color="0.4", lw=1)
        ax.plot([0, hip[0]], [0, hip[1]], color="tab:blue", lw=3)
        ax.plot([hip[0], foot[0]], [hip[1], foot[1]], color="tab:red", lw=3)
        ax.plot(*hip, "ko", ms=12)
        ax.set_xlim(hip[0] - 1.3, hip[0] + 1.3)
        ax.set_ylim(-0.3, 1.4)
        ax.set_aspect("equal")

    @staticmethod
    def to_drake_state(x):
        """[sw, st, swd, std] -> pydrake CompassGait's [stance, swing, stancedot, swingdot]."""
        return np.asarray(x, dtype=float)[..., _DRAKE_PERM]

    @staticmethod
    def from_drake_state(xd):
        """pydrake CompassGait's [stance, swing, stancedot, swingdot] -> [sw, st, swd, std]."""
        return np.asarray(xd, dtype=float)[..., _DRAKE_PERM]
