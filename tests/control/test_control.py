"""LQR and TVLQR against pydrake's own regulators."""
import numpy as np
from pydrake.examples import PendulumPlant
from pydrake.systems.controllers import (FiniteHorizonLinearQuadraticRegulator,
                                         FiniteHorizonLinearQuadraticRegulatorOptions,
                                         LinearQuadraticRegulator)
from pydrake.trajectories import PiecewisePolynomial

from lqrtree.control import lqr, tvlqr
from lqrtree.trajopt import collocate


def test_lqr_matches_pydrake(pendulum):
    K, S = lqr(pendulum, pendulum.x_goal, pendulum.u_goal)
    A, B = pendulum.jacobians(pendulum.x_goal, pendulum.u_goal)
    Kd, Sd = LinearQuadraticRegulator(A, B, pendulum.Q, pendulum.R)
    np.testing.assert_allclose(S, Sd, rtol=1e-8)
    np.testing.assert_allclose(K, Kd, rtol=1e-8)


def test_tvlqr_matches_pydrake_finite_horizon_regulator(pendulum):
    res = collocate(pendulum, np.array([2.5, 1.0]), pendulum.x_goal)
    assert res.success
    seg = res.trajectory.segments[0]
    _, Sf = lqr(pendulum, pendulum.x_goal, pendulum.u_goal)
    sol = tvlqr(pendulum, res.trajectory, Sf)[0]
    plant = PendulumPlant()
    opts = FiniteHorizonLinearQuadraticRegulatorOptions()
    opts.x0 = PiecewisePolynomial.CubicHermite(seg.t, seg.x.T, seg.xdot.T)
    opts.u0 = PiecewisePolynomial.FirstOrderHold(seg.t, seg.u.T)
    opts.Qf = Sf
    opts.input_port_index = plant.get_input_port(0).get_index()
    ref = FiniteHorizonLinearQuadraticRegulator(plant, plant.CreateDefaultContext(), seg.t0, seg.tf,
                                                pendulum.Q, pendulum.R, opts)
    for i, t in enumerate(sol.t):
        Sd = ref.S.value(t)
        assert np.linalg.norm(sol.S[i] - Sd) <= 1e-5 * np.linalg.norm(Sd)
        Kd = ref.K.value(t)
        assert np.linalg.norm(sol.K[i] - Kd) <= 1e-5 * np.linalg.norm(Kd)
    # the stored Sdot is the Riccati right-hand side: it agrees with differences of S
    dS = np.gradient(sol.S, sol.t, axis=0)
    assert np.max(np.abs(dS[2:-2] - sol.Sdot[2:-2])) < 1e-2 * np.max(np.abs(sol.Sdot))
