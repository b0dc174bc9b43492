"""The acrobot, defined through the public way to add a system (lqrtree.systems.Model), against
pydrake's AcrobotPlant: its dynamics, and its Jacobians against Drake's own automatic
differentiation of the plant."""
import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff
from pydrake.examples import AcrobotPlant

from lqrtree import kernels
from lqrtree.planner import build_options
from lqrtree.systems import get_system
from lqrtree.systems.acrobot import Acrobot


@pytest.fixture(scope="module")
def drake_acrobot():
    plant = AcrobotPlant()
    return plant, plant.CreateDefaultContext()


def states(rng, k):
    return rng.uniform([-7, -7, -6, -6], [7, 7, 6, 6], size=(k, 4)), rng.uniform(-20, 20, size=(k, 1))


def test_defaults_are_spec_and_drakes():
    a = get_system("acrobot")
    assert isinstance(a, Acrobot) and a.name == "acrobot" and a.n == 4 and a.m == 1 and not a.hybrid
    p = AcrobotPlant().CreateDefaultContext().get_numeric_parameter(0)
    for k in ("m1", "m2", "l1", "lc1", "lc2", "Ic1", "Ic2", "b1", "b2", "gravity"):
        assert getattr(a, k) == getattr(p, k)(), k
    np.testing.assert_array_equal(a.u_max, [20.0])
    np.testing.assert_array_equal(a.u_min, [-20.0])
    np.testing.assert_array_equal(a.x_goal, [np.pi, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(a.wrap_mask, [True, True, False, False])
    np.testing.assert_array_equal(a.sample_region.low, [-np.pi, -np.pi, -5, -5])
    np.testing.assert_array_equal(a.sample_region.high, [np.pi, np.pi, 5, 5])
    np.testing.assert_allclose(a.f(a.x_goal, a.u_goal), 0.0, atol=1e-14)     # upright is an equilibrium
    assert build_options(a).verifier == a.default_verifier


def test_dynamics_match_acrobot_plant(drake_acrobot):
    plant, ctx = drake_acrobot
    a = Acrobot()
    X, U = states(np.random.default_rng(0), 50)
    F = a.f(X, U)
    for x, u, f in zip(X, U, F):
        ctx.SetContinuousState(x)          # Drake's [theta1, theta2, theta1dot, theta2dot]: ours
        plant.get_input_port(0).FixValue(ctx, u)
        xdot = plant.EvalTimeDerivatives(ctx).CopyToVector()
        assert np.linalg.norm(f - xdot) <= 1e-12 * np.linalg.norm(xdot)


def test_other_parameters_match_acrobot_plant():
    kw = dict(m1=1.3, m2=0.7, l1=1.2, lc1=0.4, lc2=0.9, Ic1=0.1, Ic2=0.2, b1=0.0, b2=0.3, gravity=9.8)
    a = Acrobot(**kw)
    plant = AcrobotPlant()
    ctx = plant.CreateDefaultContext()
    par = ctx.get_mutable_numeric_parameter(0)
    for k, v in kw.items():
        getattr(par, "set_" + k)(v)
    X, U = states(np.random.default_rng(1), 10)
    for x, u in zip(X, U):
        ctx.SetContinuousState(x)
        plant.get_input_port(0).FixValue(ctx, u)
        xdot = plant.EvalTimeDerivatives(ctx).CopyToVector()
        assert np.linalg.norm(a.f(x, u) - xdot) <= 1e-12 * np.linalg.norm(xdot)


def test_jacobians_match_drakes_autodiff():
    # Drake differentiates its own plant (AutoDiffXd): an independent check of the derived A, B
    plant = AcrobotPlant().ToAutoDiffXd()
    ctx = plant.CreateDefaultContext()
    a = Acrobot()
    X, U = states(np.random.default_rng(2), 20)
    A, B = a.jacobians(X, U)
    for x, u, Ai, Bi in zip(X, U, A, B):
        xu = InitializeAutoDiff(np.concatenate([x, u]))
        ctx.SetContinuousState(xu[:4])
        plant.get_input_port(0).FixValue(ctx, xu[4:])
        J = ExtractGradient(plant.EvalTimeDerivatives(ctx).CopyToVector())
        np.testing.assert_allclose(np.hstack([Ai, Bi]), J, rtol=1e-12, atol=1e-12 * np.abs(J).max())


def test_vectorised_and_compiled_alike():
    a = Acrobot()
    X, U = states(np.random.default_rng(3), 200)
    A, B = a.jacobians(X.reshape(10, 20, 4), U.reshape(10, 20, 1))
    assert A.shape == (10, 20, 4, 4) and B.shape == (10, 20, 4, 1)
    np.testing.assert_array_equal(a.f(X, U)[7], a.f(X[7], U[7]))
    if kernels.available():
        F, Ak, Bk = kernels.jacobians_kernel(a)(X, U)
        np.testing.assert_array_equal(F, a.f(X, U))
        np.testing.assert_allclose(Ak, A.reshape(200, 4, 4), rtol=0, atol=1e-12)
        np.testing.assert_allclose(Bk, B.reshape(200, 4, 1), rtol=0, atol=1e-12)


def test_parameters_round_trip_and_checks():
    a = Acrobot(m2=1.5, torque_limit=10.0)
    b = get_system("acrobot", **a.params())
    assert b.m2 == 1.5 and b.u_max[0] == 10.0
    np.testing.assert_array_equal(b.Q, a.Q)
    with pytest.raises(ValueError, match="m1 must be a positive number"):
        Acrobot.from_params({"m1": -1.0})
    with pytest.raises(ValueError, match="b1 must be a non-negative number"):
        Acrobot.from_params({"b1": -0.1})
    with pytest.raises(ValueError, match="unknown acrobot parameter"):
        Acrobot.from_params({"l2": 2.0})


def test_tree_file_keeps_the_acrobots_parameters(tmp_path):
    import lqrtree
    from lqrtree.planner import goal_tree
    a = Acrobot(m2=1.2, torque_limit=15.0)
    tree = goal_tree(a, build_options(a, verifier="sampling"), np.random.default_rng(0))
    tree.save(tmp_path / "tree.npz")
    back = lqrtree.load(tmp_path / "tree.npz")
    assert isinstance(back.system, Acrobot) and back.system.params() == a.params()
    x = a.x_goal + np.array([0.01, -0.01, 0.0, 0.0])
    np.testing.assert_array_equal(back.controller()(0.0, x), tree.controller()(0.0, x))
