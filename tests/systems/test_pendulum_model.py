"""The pendulum model against pydrake's PendulumPlant, and its Jacobians."""
import numpy as np
from pydrake.examples import PendulumPlant


def test_dynamics_match_pydrake(pendulum, rng):
    plant = PendulumPlant()
    ctx = plant.CreateDefaultContext()
    for _ in range(50):
        x = rng.uniform([-np.pi, -8], [np.pi, 8])
        u = rng.uniform(-3, 3, size=1)
        ctx.SetContinuousState(x)
        plant.get_input_port(0).FixValue(ctx, u)
        ref = plant.EvalTimeDerivatives(ctx).CopyToVector()
        ours = pendulum.f(x, u)
        assert np.linalg.norm(ours - ref) <= 1e-9 * max(1.0, np.linalg.norm(ref))


def test_vectorised_dynamics_agree_with_single(pendulum, rng):
    X = rng.uniform(-3, 3, size=(7, 2))
    U = rng.uniform(-3, 3, size=(7, 1))
    batch = pendulum.f(X, U)
    for i in range(7):
        np.testing.assert_allclose(batch[i], pendulum.f(X[i], U[i]), rtol=0, atol=1e-14)


def test_jacobians_match_finite_differences(pendulum, rng):
    for _ in range(10):
        x = rng.uniform(-3, 3, size=2)
        u = rng.uniform(-3, 3, size=1)
        A, B = pendulum.jacobians(x, u)
        eps = 1e-6
        Afd = np.stack([(pendulum.f(x + eps * e, u) - pendulum.f(x - eps * e, u)) / (2 * eps) for e in np.eye(2)], 1)
        Bfd = np.stack([(pendulum.f(x, u + eps * e) - pendulum.f(x, u - eps * e)) / (2 * eps) for e in np.eye(1)], 1)
        np.testing.assert_allclose(A, Afd, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(B, Bfd, rtol=1e-6, atol=1e-7)


def test_wrap_keeps_velocity(pendulum):
    d = pendulum.wrap(np.array([3 * np.pi / 2, 7.0]))
    np.testing.assert_allclose(d, [-np.pi / 2, 7.0])
