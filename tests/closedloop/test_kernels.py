"""The compiled RK4 step (lqrtree.kernels) against the numpy one it replaces: the same numbers."""
import numpy as np
import pytest

from lqrtree import kernels
from lqrtree.closedloop import simulation
from lqrtree.systems import Pendulum, System, get_system
from lqrtree.systems.cart_pole import CartPole
from lqrtree.systems.compass_gait import CompassGait

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba not installed")


class HandWritten(System):
    """A system written by hand against the System interface (not a Model): numpy only."""

    name, n, m = "hand-written", 2, 1
    wrap_mask = np.array([True, False])
    u_min, u_max = np.array([-3.0]), np.array([3.0])

    def f(self, x, u):
        return np.stack([x[..., 1], u[..., 0] - np.sin(x[..., 0])], axis=-1)


def _numpy_rk4(monkeypatch):
    monkeypatch.setattr(simulation, "rk4_kernel", lambda sys: None)


def test_kernel_step_matches_numpy(monkeypatch):
    rng = np.random.default_rng(0)
    for sys_ in (get_system("compass-gait"), CompassGait(mass_hip=7.0, mass_leg=3.0, a=0.6, b=0.4, gravity=9.81),
                 get_system("cart-pole"), CartPole(mass_cart=2.0, mass_pole=0.5, length=0.8),
                 get_system("pendulum"), Pendulum(mass=1.3, damping=0.0)):
        X = rng.uniform([-1.2, -1.2, -4, -4], [1.2, 1.2, 4, 4], size=(300, 4))[:, :sys_.n]
        U = rng.uniform(-20, 20, size=(300, 1))
        H = rng.uniform(0.0, 0.01, size=300)
        step = kernels.rk4_kernel(sys_)
        assert step is not None
        fast = [simulation.rk4_held(sys_, X, U, 0.005), simulation.rk4_held(sys_, X, U, H)]
        with monkeypatch.context() as m:
            _numpy_rk4(m)
            slow = [simulation.rk4_held(sys_, X, U, 0.005), simulation.rk4_held(sys_, X, U, H)]
        for a, b in zip(fast, slow):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_kernel_only_for_a_systems_own_f():
    class Other(CompassGait):
        def f(self, x, u):
            return super().f(x, u)

    class OtherCartPole(CartPole):
        def f(self, x, u):
            return super().f(x, u)
    assert kernels.rk4_kernel(Other()) is None and kernels.rk4_kernel(OtherCartPole()) is None
    assert kernels.rk4_kernel(HandWritten()) is None         # not a Model: numpy
    assert kernels.rk4_kernel(get_system("pendulum")) is not None


def test_hybrid_rollouts_unchanged(monkeypatch):
    # open loop with a torque that makes the walker strike: impacts, their times and the states
    w = get_system("compass-gait")
    rng = np.random.default_rng(1)
    X0 = np.array([0.2, -0.2, -1.2, 0.9]) + rng.uniform(-0.05, 0.05, size=(40, 4))
    pol = lambda t, X: np.tile([[np.sin(3 * t)]], (len(X), 1))     # noqa: E731
    fast = simulation.simulate(w, pol, X0, 1.5, 0.005)
    _numpy_rk4(monkeypatch)
    slow = simulation.simulate(w, pol, X0, 1.5, 0.005)
    assert fast.impacts.sum() >= 20
    np.testing.assert_array_equal(fast.impacts, slow.impacts)
    np.testing.assert_array_equal(fast.fallen, slow.fallen)
    np.testing.assert_allclose(fast.x, slow.x, rtol=0, atol=1e-10)
    for a, b in zip(fast.impact_times, slow.impact_times):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_cart_pole_rollouts_unchanged(monkeypatch):
    cp = get_system("cart-pole")
    rng = np.random.default_rng(2)
    X0 = cp.sample_region.sample(rng, 30)
    pol = lambda t, X: np.clip(-40.0 * X[:, 1:2] + 20 * np.sin(5 * t), -100, 100)     # noqa: E731
    fast = simulation.simulate(cp, pol, X0, 2.0, 0.01)
    _numpy_rk4(monkeypatch)
    slow = simulation.simulate(cp, pol, X0, 2.0, 0.01)
    np.testing.assert_array_equal(fast.fallen, slow.fallen)
    np.testing.assert_allclose(fast.x, slow.x, rtol=0, atol=1e-10)


def test_compiled_fixed_point_policy_is_the_numpy_one(small_pendulum_tree, monkeypatch):
    # closed loops from states in and out of the funnels (hand-overs, re-entries, saturation,
    # states in no funnel): the compiled call gives the numpy call's inputs and clocks
    from lqrtree.evaluation import rollouts
    tree = small_pendulum_tree[0]
    X0 = tree.system.sample_states(tree.system.sample_region, np.random.default_rng(4), 60)
    fast = rollouts(tree, X0, duration=3.0)
    with monkeypatch.context() as m:
        m.setattr(kernels, "available", lambda: False)
        slow = rollouts(tree, X0, duration=3.0)
    np.testing.assert_allclose(fast.u, slow.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.x, slow.x, rtol=0, atol=1e-9)


def _passive_branch(sys_, x0, duration, torque=0.0):
    """A TVLQR grid solution along an open-loop rollout (no impact on the way)."""
    from lqrtree.control import tvlqr
    from lqrtree.trajectory import Segment, Trajectory
    pol = lambda t, X: np.full((len(X), 1), torque)       # noqa: E731
    roll = simulation.simulate(sys_, pol, np.asarray(x0, float)[None], duration, 0.01)
    assert roll.impacts[0] == 0 and not roll.fallen[0]
    x, u = roll.x[0], roll.u[0]
    seg = Segment(roll.t, x, u, sys_.f(x, u))
    return tvlqr(sys_, Trajectory([seg]), 50.0 * np.eye(4))[0]


def test_sampling_verifier_kernel_matches_numpy(monkeypatch):
    from lqrtree.funnels import sampling as verification
    from lqrtree.funnels.options import VerifierOptions
    from lqrtree.funnels.sampling import sampling_rho
    cases = [(get_system("compass-gait"), [0.25, -0.25, -1.0, -1.2], 0.3, 0.0),
             (get_system("cart-pole"), [0.0, 2.5, 0.0, 1.0], 0.5, 2.0)]
    for sys_, x0, dur, torque in cases:
        sol = _passive_branch(sys_, x0, dur, torque)
        assert verification.sampling_kernel(sys_, sol, np.zeros((len(sol.t), 3, 4))) is not None
        fast = sampling_rho(sys_, sol, 1.0, VerifierOptions(), np.random.default_rng(0))
        with monkeypatch.context() as m:
            m.setattr(verification, "sampling_kernel", lambda *a: None)
            slow = sampling_rho(sys_, sol, 1.0, VerifierOptions(), np.random.default_rng(0))
        assert np.all(slow[:-1] > 0) and not np.all(slow == slow[-1])     # a real search
        np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=0)
    assert verification.sampling_kernel(HandWritten(), sol, np.zeros((1, 3, 2))) is None


def test_compiled_walker_model_derivatives_are_the_numpy_ones():
    w = get_system("compass-gait")
    rng = np.random.default_rng(2)
    X, U = rng.uniform([-1, -1, -4, -4], [1, 1, 4, 4], (300, 4)), rng.uniform(-3, 3, (300, 1))
    F, A, B = kernels.jacobians_kernel(w)(X, U)
    A2, B2 = w.jacobians(X, U)
    np.testing.assert_array_equal(F, w.f(X, U))
    np.testing.assert_allclose(A, A2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(B, B2, rtol=0, atol=1e-12)
    rj = kernels.reset_kernel(w)
    for x in X[:100]:
        r, J = rj(x)
        np.testing.assert_allclose(r, w.reset(x), rtol=0, atol=1e-12)
        np.testing.assert_allclose(J, w.reset_jacobian(x), rtol=0, atol=1e-12)

    class Other(CompassGait):
        def reset(self, x):
            return super().reset(x)
    assert kernels.reset_kernel(Other()) is None and kernels.jacobians_kernel(Other()) is not None
    assert kernels.jacobians_kernel(HandWritten()) is None and kernels.reset_kernel(get_system("cart-pole")) is None
    for sys_ in (get_system("cart-pole"), get_system("pendulum")):         # every model has them
        Xs, Us = X[:, :sys_.n], U[:, :sys_.m]
        F, A, B = kernels.jacobians_kernel(sys_)(Xs, Us)
        A2, B2 = sys_.jacobians(Xs, Us)
        np.testing.assert_array_equal(F, sys_.f(Xs, Us))
        np.testing.assert_allclose(A, A2, rtol=0, atol=1e-12)
        np.testing.assert_allclose(B, B2, rtol=0, atol=1e-12)


def test_compiled_cart_pole_tree_calls_are_the_numpy_ones(monkeypatch):
    # a cart-pole tree's closed loops from states in its funnels and in none (re-look-ups,
    # hand-overs, saturation): the compiled calls (kernels.batch_law) give the numpy oracle's
    # states, inputs and clocks
    from lqrtree.planner import build_options
    from lqrtree.funnels.geometry import ellipsoid_samples
    from lqrtree.planner import build
    from lqrtree.policy import BatchPolicy
    cp = get_system("cart-pole")
    tree, _ = build(cp, build_options(cp, max_iter=3, max_samples=6, seed=4))
    rng = np.random.default_rng(3)
    fl = tree.flat()
    rows = rng.choice(np.nonzero(fl.rho > 0)[0], 20)
    inside = [fl.x0[r] + ellipsoid_samples(fl.form[r], 0.5 * fl.rho[r], 1, rng)[0] for r in rows]
    X0 = np.concatenate([inside, cp.sample_region.sample(rng, 20)])

    def run():
        pol = BatchPolicy(tree)
        pol.reset(len(X0))
        roll = simulation.simulate(cp, pol, X0, 4.0, cp.control_dt)
        return pol, roll
    pf, fast = run()
    assert pf.fast.batched
    with monkeypatch.context() as m:
        m.setattr(kernels, "available", lambda: False)
        ps, slow = run()
    assert not ps.fast.batched
    assert np.isfinite(ps.last_lookup).sum() >= 5         # loops that looked up again on the way
    np.testing.assert_array_equal(fast.fallen, slow.fallen)
    # (the law's Hermite nominal is summed in another order: 4 s of closed loop grow it to ~4e-12)
    np.testing.assert_allclose(fast.x, slow.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.u, slow.u, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(pf.piece, ps.piece)
    np.testing.assert_allclose(pf.offset, ps.offset, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pf.last_lookup, ps.last_lookup)
