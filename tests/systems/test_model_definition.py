"""The public way to add a system (lqrtree.systems.Model): what it derives from one definition."""
import numpy as np
import pytest

from lqrtree import kernels
from lqrtree.closedloop import simulation
from lqrtree.systems import Box, Model, get_system, register
from lqrtree.systems import derive


class Ball(Model):
    """A ball on a spring above the floor, with drag; it bounces (restitution e) at height 0."""

    name = "test-ball"
    states = ("z", "zdot")
    inputs = ("force",)
    parameters = {"mass": 0.5, "stiffness": 3.0, "rest": 1.0, "drag": 0.05, "e": 0.8, "gravity": 9.81,
                  "force_limit": 5.0}
    input_limits = ("force_limit",)
    nonnegative = ("drag",)
    Q, R = np.eye(2), np.array([[1.0]])
    sample_region = Box(np.array([0.0, -3.0]), np.array([2.0, 3.0]))

    def dynamics(self, x, u):
        z, v = x
        return v, (u[0] - self.stiffness * (z - self.rest) - self.drag * v * abs(v)) / self.mass - self.gravity

    def impact_guard(self, x):
        return x[0]

    def impact_reset(self, x):
        return -x[0], -self.e * x[1]

    def impact_active(self, x):
        return x[1] < 0.0

    def impact_seen(self, x_prev, x):
        return (x_prev[1] < 0.0) & (x[1] > 0.0) & (x[0] < 0.05)

    def fall(self, x):
        return np.sqrt(x[0] * x[0] + x[1] * x[1]) > 100.0


def num_jac(fun, x, h=1e-6):
    return np.stack([(fun(x + h * e) - fun(x - h * e)) / (2 * h) for e in np.eye(len(x))], axis=-1)


def test_f_is_the_definitions_own_arithmetic():
    b = Ball(mass=0.7)
    rng = np.random.default_rng(0)
    X, U = rng.uniform(-2, 2, (50, 2)), rng.uniform(-5, 5, (50, 1))
    F = b.f(X, U)
    for x, u, f in zip(X, U, F):
        # the definition called on floats, as its author wrote it: the same numbers, bit for bit
        assert tuple(f) == tuple(map(float, Ball.dynamics(b, x, u)))
    assert b.f(X.reshape(5, 10, 2), np.array([1.0])).shape == (5, 10, 2)      # broadcasts


def test_derived_derivatives_are_exact():
    b = Ball()
    rng = np.random.default_rng(1)
    for x, u in zip(rng.uniform(-2, 2, (10, 2)), rng.uniform(-5, 5, (10, 1))):
        A, B = b.jacobians(x, u)
        np.testing.assert_allclose(A, num_jac(lambda z: b.f(z, u), x), rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(B, num_jac(lambda w: b.f(x, w), u), rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(b.reset_jacobian(x), num_jac(b.reset, x), rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(b.guard_gradient(x), [1.0, 0.0])


def test_hybrid_parts():
    b = Ball()
    assert b.hybrid and not Model.hybrid
    x = np.array([[0.3, -1.0], [-0.01, -2.0], [0.5, 1.0]])
    np.testing.assert_array_equal(b.guard(x), x[:, 0])
    np.testing.assert_array_equal(b.guard_active(x), [True, True, False])
    np.testing.assert_allclose(b.reset(x[1]), [0.01, 1.6])
    assert b.impact_detected(np.array([0.01, -1.0]), np.array([0.0, 0.9]))
    assert not b.fallen(x).any() and b.fallen(np.array([200.0, 0.0]))


def test_symbolic_model_is_f():
    import pydrake.symbolic as sym
    b = Ball()
    X = [sym.Variable(f"x{i}") for i in range(2)]
    U = [sym.Variable("u")]
    F = b.f_symbolic(np.array(X), np.array(U))
    x, u = np.array([0.4, -1.3]), np.array([2.0])
    env = dict(zip(X + U, np.concatenate([x, u])))
    np.testing.assert_allclose([(e if isinstance(e, sym.Expression) else sym.Expression(e)).Evaluate(env) for e in F], b.f(x, u), rtol=1e-15)


@pytest.mark.skipif(not kernels.available(), reason="numba not installed")
def test_compiled_kernels_are_the_numpy_ones(monkeypatch):
    b = Ball()
    rng = np.random.default_rng(2)
    X, U = rng.uniform([0.1, -3], [2, 3], (40, 2)), rng.uniform(-5, 5, (40, 1))
    np.testing.assert_array_equal(kernels.rk4_kernel(b)(X, U, 0.01),
                                  simulation.rk4_step(lambda z, s: b.f(z, U), X, 0.01))
    F, A, B = kernels.jacobians_kernel(b)(X, U)
    np.testing.assert_array_equal(F, b.f(X, U))
    np.testing.assert_allclose(A, b.jacobians(X, U)[0], rtol=0, atol=1e-12)
    r, J = kernels.reset_kernel(b)(X[0])
    np.testing.assert_array_equal(r, b.reset(X[0]))
    np.testing.assert_allclose(J, b.reset_jacobian(X[0]), rtol=0, atol=1e-12)
    # open-loop bounces: the same strikes and states with the numpy step
    pol = lambda t, X: np.zeros((len(X), 1))            # noqa: E731
    fast = simulation.simulate(b, pol, X[:10], 2.0, 0.01)
    monkeypatch.setattr(simulation, "rk4_kernel", lambda sys: None)
    slow = simulation.simulate(b, pol, X[:10], 2.0, 0.01)
    assert fast.impacts.sum() >= 5
    np.testing.assert_array_equal(fast.impacts, slow.impacts)
    np.testing.assert_allclose(fast.x, slow.x, rtol=0, atol=1e-12)


def test_a_replaced_method_has_no_kernel():
    class Own(Ball):
        def f(self, x, u):
            return super().f(x, u)
    assert Own.derived("reset") and not Own.derived("f")
    assert kernels.rk4_kernel(Own()) is None


def test_definition_errors_are_one_line():
    class Branches(Ball):
        def dynamics(self, x, u):
            return (x[1], -x[0]) if x[0] > 0 else (x[1], x[0])
    with pytest.raises(TypeError, match="cannot branch on its state"):
        Branches()

    class Short(Ball):
        def dynamics(self, x, u):
            return (x[1],)
    with pytest.raises(ValueError, match="returns 1 values, expected 2"):
        Short()
    with pytest.raises(ValueError, match="mass must be a positive number"):
        Ball(mass=0.0)


def test_programs_are_cached_and_keyed_by_the_definition(tmp_path, monkeypatch):
    monkeypatch.setenv("LQRTREE_CACHE_DIR", str(tmp_path))
    p1 = derive.programs(Ball)
    assert len(list(tmp_path.glob("model-*.json"))) == 1
    assert derive.programs(Ball) == p1                                # read back

    class Stiffer(Ball):
        def dynamics(self, x, u):
            return x[1], (u[0] - 2.0 * self.stiffness * (x[0] - self.rest)) / self.mass
    assert derive.programs(Stiffer)["key"] != p1["key"]


def test_registered_model_is_a_system_by_name():
    register("test-ball", lambda **p: Ball.from_params(p))
    b = get_system("test-ball", mass=0.9)
    assert isinstance(b, Ball) and b.mass == 0.9
    assert get_system("test-ball", **b.params()).params() == b.params()


@pytest.mark.parametrize("name", ["pendulum", "cart-pole", "compass-gait", "acrobot"])
def test_a_model_unpickled_in_a_fresh_process_has_its_methods(name):
    """A build worker receives its system pickled, in a process that has made no model yet: the
    derived methods must be there (a walker's workers once failed on System.f)."""
    import pickle
    import subprocess
    import sys as _sys
    s = get_system(name)
    X = s.sample_states(s.sample_region, np.random.default_rng(0), 3)
    U = np.full((3, s.m), 0.3)
    code = ("import pickle, sys, numpy as np; s, X, U = pickle.loads(sys.stdin.buffer.read()); "
            "out = [s.f(X, U)] + ([s.reset(X), s.guard(X)] if s.hybrid else []); "
            "sys.stdout.buffer.write(pickle.dumps(out))")
    r = subprocess.run([_sys.executable, "-c", code], input=pickle.dumps((s, X, U)), capture_output=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr.decode()[-500:]
    want = [s.f(X, U)] + ([s.reset(X), s.guard(X)] if s.hybrid else [])
    for a, b in zip(pickle.loads(r.stdout), want):
        np.testing.assert_array_equal(a, b)
