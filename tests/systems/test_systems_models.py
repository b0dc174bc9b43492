"""The cart-pole and compass-gait models against independent pydrake models.

Cart-pole: a MultibodyPlant parsed from Drake's own cart_pole.sdf.  Compass gait: pydrake's
``examples.CompassGait`` (continuous dynamics, energies, and its witness/collision handling run
through a Simulator), plus a replica of Drake's floating-base impact computation.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pydrake.common import FindResourceOrThrow
from pydrake.examples import CompassGait as DrakeCompassGait
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator

from lqrtree.systems import get_system
from lqrtree.systems.cart_pole import CartPole
from lqrtree.systems.compass_gait import CompassGait
from lqrtree.planner import build_options

RTOL = 1e-9


def rel_err(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), 1e-300)


def num_jac(fun, x, h=1e-6):
    """Central finite differences of fun: R^n -> R^k, shape (k, n)."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


# ---- cart-pole ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cart_pole_plant():
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(FindResourceOrThrow("drake/examples/multibody/cart_pole/cart_pole.sdf"))
    plant.Finalize()
    return plant, plant.CreateDefaultContext()


def test_cart_pole_registry_and_defaults():
    sys = get_system("cart-pole")
    assert isinstance(sys, CartPole) and sys.name == "cart-pole"
    assert sys.n == 4 and sys.m == 1
    np.testing.assert_array_equal(sys.wrap_mask, [False, True, False, False])
    np.testing.assert_array_equal(sys.x_goal, [0.0, np.pi, 0.0, 0.0])
    np.testing.assert_array_equal(sys.u_max, [100.0])
    np.testing.assert_array_equal(sys.u_min, [-100.0])
    np.testing.assert_array_equal(sys.Q, np.diag([0.1, 10.0, 0.1, 1.0]))
    np.testing.assert_array_equal(sys.R, [[0.003]])
    col = build_options(sys).collocation
    assert col.alternative_windings and col.closed_loop_nominal and col.knots == 31
    np.testing.assert_array_equal(sys.sample_region.high, [1.0, np.pi, 2.0, 4.0])
    # the upright goal is an equilibrium
    np.testing.assert_allclose(sys.f(sys.x_goal, sys.u_goal), 0.0, atol=1e-14)
    assert CartPole(force_limit=10.0).u_max[0] == 10.0


def test_cart_pole_matches_multibody_plant(cart_pole_plant):
    plant, ctx = cart_pole_plant
    assert plant.GetPositionNames() == ["CartPole_CartSlider_x", "CartPole_PolePin_q"]
    sys = CartPole()
    rng = np.random.default_rng(1)
    pole = plant.GetBodyByName("Pole")
    for _ in range(20):
        x = rng.uniform([-2, -4, -3, -8], [2, 4, 3, 8])
        u = rng.uniform(-30, 30, 1)
        plant.SetPositionsAndVelocities(ctx, x)   # same order and signs as ours
        plant.get_actuation_input_port().FixValue(ctx, u)
        xdot = plant.EvalTimeDerivatives(ctx).CopyToVector()
        assert rel_err(sys.f(x, u), xdot) < RTOL
        # theta = 0 hanging down, pole mass at (x + l sin th, -l cos th)
        p = plant.EvalBodyPoseInWorld(ctx, pole).translation()
        np.testing.assert_allclose(sys.pole_position(x), p[[0, 2]], atol=1e-12)


def test_cart_pole_vectorised():
    sys = CartPole()
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, 5, 4))
    u = rng.normal(size=(3, 5, 1))
    F = sys.f(x, u)
    A, B = sys.jacobians(x, u)
    assert F.shape == (3, 5, 4) and A.shape == (3, 5, 4, 4) and B.shape == (3, 5, 4, 1)
    np.testing.assert_allclose(F[1, 2], sys.f(x[1, 2], u[1, 2]), rtol=1e-15)
    np.testing.assert_allclose(A[2, 4], sys.jacobians(x[2, 4], u[2, 4])[0], rtol=1e-15)
    assert sys.f(x, np.array([1.0])).shape == (3, 5, 4)       # input broadcast


def test_cart_pole_jacobians_vs_finite_differences():
    sys = CartPole()
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = rng.uniform([-2, -4, -3, -8], [2, 4, 3, 8])
        u = rng.uniform(-30, 30, 1)
        A, B = sys.jacobians(x, u)
        assert rel_err(A, num_jac(lambda z: sys.f(z, u), x)) < 1e-6
        assert rel_err(B, num_jac(lambda w: sys.f(x, w), u)) < 1e-6


def test_cart_pole_conserves_energy_unforced():
    sys = CartPole()
    x0 = np.array([0.1, 2.0, 0.5, -1.0])
    sol = solve_ivp(lambda t, x: sys.f(x, [0.0]), (0, 2), x0, rtol=1e-11, atol=1e-11)
    assert abs(sys.energy(sol.y[:, -1]) - sys.energy(x0)) < 1e-8


# ---- compass gait ---------------------------------------------------------------------------------
def drake_cg_context(drake_cg, sys, ctx=None):
    ctx = drake_cg.CreateDefaultContext() if ctx is None else ctx
    p = ctx.get_mutable_numeric_parameter(0)
    p.set_mass_hip(sys.mass_hip)
    p.set_mass_leg(sys.mass_leg)
    p.set_length_leg(sys.l)
    p.set_center_of_mass_leg(sys.b)          # Drake's b: hip to the leg's point mass
    p.set_gravity(sys.gravity)
    p.set_slope(sys.slope)
    return ctx


@pytest.fixture(scope="module")
def drake_cg():
    return DrakeCompassGait()


def random_cg_states(rng, k):
    return rng.uniform([-1.2, -1.2, -4, -4], [1.2, 1.2, 4, 4], size=(k, 4))


def pre_impact_states(rng, k):
    """States exactly on the active guard with the guard decreasing (a real heel strike)."""
    out = []
    while len(out) < k:
        st = rng.uniform(0.05, 0.6)
        std = rng.uniform(0.2, 2.5)
        swd = rng.uniform(-2.0, 2.0)
        if std + swd > 0.1:                  # d guard/dt = -(std + swd) < 0
            out.append([-st, st, swd, std])
    return np.array(out)


def test_compass_gait_defaults():
    sys = get_system("compass-gait")
    assert isinstance(sys, CompassGait) and sys.hybrid and sys.x_goal is None
    assert (sys.mass_hip, sys.mass_leg, sys.a, sys.b, sys.l) == (10.0, 5.0, 0.5, 0.5, 1.0)
    assert sys.gravity == 9.8 and sys.slope == 0.0 and sys.guard_direction == -1
    np.testing.assert_array_equal(sys.u_max, [20.0])
    np.testing.assert_array_equal(sys.R, [[15.0]])
    np.testing.assert_array_equal(sys.Q, np.diag([10.0, 10.0, 1.0, 1.0]))
    x = np.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(sys.to_drake_state(x), [0.2, 0.1, 0.4, 0.3])
    np.testing.assert_array_equal(sys.from_drake_state(sys.to_drake_state(x)), x)


def test_compass_gait_matches_drake_dynamics(drake_cg):
    sys = CompassGait()
    ctx = drake_cg_context(drake_cg, sys)
    rng = np.random.default_rng(4)
    for x in random_cg_states(rng, 25):
        u = rng.uniform(-20, 20, 1)
        ctx.SetContinuousState(sys.to_drake_state(x))
        drake_cg.get_input_port(0).FixValue(ctx, u)
        xdot = sys.from_drake_state(drake_cg.EvalTimeDerivatives(ctx).CopyToVector())
        assert rel_err(sys.f(x, u), xdot) < RTOL
        assert abs(sys.kinetic_energy(x) - drake_cg.EvalKineticEnergy(ctx)) < 1e-12
        assert abs(sys.potential_energy(x) - drake_cg.EvalPotentialEnergy(ctx)) < 1e-12
    # B = [+1, -1] in [swing, stance] order: torque response equals M^-1 B
    A, B = sys.jacobians(x, u)
    np.testing.assert_allclose(B[2:, 0], np.linalg.solve(sys.mass_matrix(x), [1.0, -1.0]),
                               rtol=1e-12)


def test_compass_gait_other_parameters_match_drake(drake_cg):
    sys = CompassGait(mass_hip=7.0, mass_leg=3.0, a=0.6, b=0.4, gravity=9.81, slope=0.05)
    ctx = drake_cg_context(drake_cg, sys)
    rng = np.random.default_rng(5)
    for x in random_cg_states(rng, 5):
        u = rng.uniform(-20, 20, 1)
        ctx.SetContinuousState(sys.to_drake_state(x))
        drake_cg.get_input_port(0).FixValue(ctx, u)
        xdot = sys.from_drake_state(drake_cg.EvalTimeDerivatives(ctx).CopyToVector())
        assert rel_err(sys.f(x, u), xdot) < RTOL


def test_compass_gait_vectorised():
    sys = CompassGait()
    rng = np.random.default_rng(6)
    x = rng.normal(size=(2, 3, 4))
    u = rng.normal(size=(2, 3, 1))
    A, B = sys.jacobians(x, u)
    assert sys.f(x, u).shape == (2, 3, 4) and A.shape == (2, 3, 4, 4) and B.shape == (2, 3, 4, 1)
    assert sys.reset(x).shape == (2, 3, 4) and sys.reset_jacobian(x).shape == (2, 3, 4, 4)
    assert sys.guard(x).shape == (2, 3) and sys.guard_gradient(x).shape == (2, 3, 4)
    assert sys.guard_active(x).shape == (2, 3) and sys.fallen(x).shape == (2, 3)
    np.testing.assert_allclose(sys.reset(x)[1, 2], sys.reset(x[1, 2]), rtol=1e-15)
    np.testing.assert_allclose(sys.reset_jacobian(x)[0, 1], sys.reset_jacobian(x[0, 1]),
                               rtol=1e-15)
    np.testing.assert_allclose(A[1, 0], sys.jacobians(x[1, 0], u[1, 0])[0], rtol=1e-15)


def test_compass_gait_jacobians_vs_finite_differences():
    sys = CompassGait()
    rng = np.random.default_rng(7)
    for x in random_cg_states(rng, 10):
        u = rng.uniform(-20, 20, 1)
        A, B = sys.jacobians(x, u)
        assert rel_err(A, num_jac(lambda z: sys.f(z, u), x)) < 1e-6
        assert rel_err(B, num_jac(lambda w: sys.f(x, w), u)) < 1e-6
        assert rel_err(sys.reset_jacobian(x), num_jac(sys.reset, x)) < 1e-6
        assert rel_err(sys.guard_gradient(x), num_jac(sys.guard, x)) < 1e-9


def drake_floating_base_reset(sys, x):
    """Replica of Drake's CompassGait::CollisionDynamics (floating-base impulse projection)."""
    m, mh, a, b, l = sys.mass_leg, sys.mass_hip, sys.a, sys.b, sys.l
    st, sw, std, swd = sys.to_drake_state(x)
    cst, csw, sst, ssw, c = np.cos(st), np.cos(sw), np.sin(st), np.sin(sw), np.cos(sw - st)
    k = m * a + m * l + mh * l
    M = np.array([[2 * m + mh, 0, k * cst, -m * b * csw],
                  [0, 2 * m + mh, -k * sst, m * b * ssw],
                  [k * cst, -k * sst, m * a * a + (m + mh) * l * l, -m * l * b * c],
                  [-m * b * csw, m * b * ssw, -m * l * b * c, m * b * b]])
    J = np.array([[1, 0, l * cst, -l * csw], [0, 1, -l * sst, l * ssw]])
    v = np.array([0.0, 0.0, std, swd])
    Minv = np.linalg.inv(M)
    v_post = v - Minv @ J.T @ np.linalg.solve(J @ Minv @ J.T, J @ v)
    x_post = sys.from_drake_state(np.array([sw, st, v_post[3], v_post[2]]))
    return x_post, v_post, M, J


def test_reset_matches_drake_collision_formula():
    sys = CompassGait()
    rng = np.random.default_rng(8)
    states = np.concatenate([random_cg_states(rng, 10), pre_impact_states(rng, 10)])
    for x in states:
        x_post, v_post, M, J = drake_floating_base_reset(sys, x)
        assert rel_err(sys.reset(x), x_post) < RTOL
        np.testing.assert_allclose(J @ v_post, 0.0, atol=1e-12)   # new stance toe at rest
        # the minimal-coordinate energy after the swap is the whole walker's energy
        assert abs(sys.kinetic_energy(sys.reset(x)) - 0.5 * v_post @ M @ v_post) < 1e-10


def test_impact_loses_kinetic_energy():
    sys = CompassGait()
    rng = np.random.default_rng(9)
    x = pre_impact_states(rng, 50)
    ke_pre, ke_post = sys.kinetic_energy(x), sys.kinetic_energy(sys.reset(x))
    assert np.all(ke_post < ke_pre)
    # positions are continuous through the impact: the hip stays where it was
    xp = sys.reset(x)
    np.testing.assert_allclose(sys.hip_position(x) - sys.foot_positions(x),
                               sys.hip_position(xp), atol=1e-12)


def test_guard_geometry():
    sys = CompassGait()
    rng = np.random.default_rng(10)
    x = pre_impact_states(rng, 20)
    np.testing.assert_allclose(sys.guard(x), 0.0, atol=1e-15)
    assert np.all(sys.guard_active(x))
    feet = sys.foot_positions(x)
    np.testing.assert_allclose(feet[:, 1], 0.0, atol=1e-12)     # swing toe on the ground ...
    assert np.all(feet[:, 0] > 0)                               # ... in front (+x)
    # after the swap the trailing leg is behind: not an impact
    assert not np.any(sys.guard_active(sys.reset(x)))
    # legs together (mid-stance scuff) is not an impact
    assert not sys.guard_active(np.array([-0.1, -0.1, -2.0, 1.0]))
    # swing foot above the ground in front while the guard is positive
    above = np.array([-0.35, 0.3, -1.0, 1.0])
    assert sys.guard(above) > 0 and sys.foot_positions(above)[1] > 0
    assert abs(sys.hip_height(above) - np.cos(0.3)) < 1e-15
    assert sys.fallen(np.array([0.0, 1.6, 0, 0])) and sys.fallen(np.array([-1.6, 0.0, 0, 0]))
    assert not sys.fallen(above)


def simulate_ours(sys, x0, u, T):
    """Reference hybrid integration with tight tolerances (one impact at most)."""
    def hit(t, x):
        return sys.guard(x) if sys.guard_active(x) else 1.0
    hit.terminal, hit.direction = True, -1
    rhs = lambda t, x: sys.f(x, u)
    s1 = solve_ivp(rhs, (0.0, T), x0, events=hit, rtol=1e-12, atol=1e-12)
    if not s1.t_events[0].size:
        return s1.y[:, -1], None
    te, xe = s1.t_events[0][0], s1.y_events[0][0]
    s2 = solve_ivp(rhs, (te, T), sys.reset(xe), rtol=1e-12, atol=1e-12)
    return s2.y[:, -1], xe


def simulate_drake(drake_cg, sys, x0, u, T):
    sim = Simulator(drake_cg)
    ctx = drake_cg_context(drake_cg, sys, sim.get_mutable_context())
    drake_cg.get_input_port(0).FixValue(ctx, u)
    ctx.SetContinuousState(sys.to_drake_state(x0))
    ctx.SetAccuracy(1e-12)
    sim.get_mutable_integrator().set_target_accuracy(1e-12)
    sim.Initialize()
    sim.AdvanceTo(T)
    xT = sys.from_drake_state(ctx.get_continuous_state_vector().CopyToVector())
    return xT, ctx.get_discrete_state(0).GetAtIndex(0), ctx.get_abstract_state(0).get_value()


def test_impact_matches_drake_simulation(drake_cg):
    sys = CompassGait()
    rng = np.random.default_rng(11)
    T = 0.05
    for x_strike in pre_impact_states(rng, 4):
        u = rng.uniform(-5, 5, 1)
        # back off from the strike so that both simulators localise the impact themselves
        back = solve_ivp(lambda t, x: sys.f(x, u), (0.0, -0.02), x_strike, rtol=1e-12, atol=1e-12)
        x0 = back.y[:, -1]
        assert sys.guard(x0) > 0
        ours, xe = simulate_ours(sys, x0, u, T)
        drake, toe, left_stance = simulate_drake(drake_cg, sys, x0, u, T)
        assert xe is not None and not left_stance           # exactly one impact in both
        np.testing.assert_allclose(ours, drake, rtol=0, atol=1e-8 * (1 + np.abs(drake).max()))
        # Drake's stance toe moved forward (+x) by our step length
        assert abs(toe - sys.foot_positions(xe)[0]) < 1e-8 and toe > 0


def test_mid_stance_scuff_is_not_an_impact_in_drake_either(drake_cg):
    sys = CompassGait()
    # swing leg passes the stance leg (legs together at th < 0), then no heel strike yet
    x0 = np.array([0.2, -0.15, -3.0, 0.8])
    T = 0.1
    ours, xe = simulate_ours(sys, x0, [0.0], T)
    drake, toe, left_stance = simulate_drake(drake_cg, sys, x0, [0.0], T)
    assert xe is None and left_stance and toe == 0.0
    assert ours[0] < ours[1] and sys.guard(ours) > 0          # swing leg now in front
    np.testing.assert_allclose(ours, drake, atol=1e-8)
