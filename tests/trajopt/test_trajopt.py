"""Direct collocation: feasible solutions satisfy the dynamics and the bounds; failures are results."""
import numpy as np
from scipy.integrate import solve_ivp

from lqrtree.trajopt import CollocationOptions, collocate


def test_point_to_point_solution_is_dynamically_feasible(pendulum):
    xs = np.array([2.5, 1.0])
    res = collocate(pendulum, xs, pendulum.x_goal, rng=np.random.default_rng(0))
    assert res.success, res.status
    seg = res.trajectory.segments[0]
    np.testing.assert_allclose(seg.x[0], xs, atol=1e-6)
    np.testing.assert_allclose(seg.x[-1], pendulum.x_goal, atol=1e-6)
    assert np.all(seg.u <= pendulum.u_max + 1e-6) and np.all(seg.u >= pendulum.u_min - 1e-6)
    lo, hi = CollocationOptions().duration_bounds
    assert lo - 1e-9 <= res.trajectory.duration <= hi + 1e-9
    # integrate the true dynamics open loop with the first-order-hold input: lands near the end
    sol = solve_ivp(lambda t, x: pendulum.f(x, seg(t)[1]), (seg.t0, seg.tf), xs, rtol=1e-10, atol=1e-10,
                    dense_output=True)
    xt = sol.y.T[-1]
    # Hermite-Simpson is 4th order; with 21 knots the open-loop drift stays small
    assert np.linalg.norm(pendulum.wrap(xt - pendulum.x_goal)) < 5e-2
    # and the interpolant agrees with the integrated trajectory along the way
    tq = np.linspace(seg.t0, seg.tf, 50)
    err = np.max(np.abs(sol.sol(tq).T - seg(tq)[0]))
    assert err < 5e-2


def test_infeasible_problem_is_reported_not_raised(pendulum):
    # one tenth of a second cannot reverse a 5 rad/s swing with 3 N m
    opts = CollocationOptions(duration_bounds=(0.05, 0.1), fallback=False)
    res = collocate(pendulum, np.array([0.0, 5.0]), pendulum.x_goal, options=opts)
    assert not res.success and res.trajectory is None
    # the solver ran and said why: infeasible constraints, not "not available" or a time-out
    assert res.solver == "snopt" and "Infeasible" in res.status, res.status


def test_timeout_is_a_failure(pendulum):
    opts = CollocationOptions(timeout_s=1e-4)
    res = collocate(pendulum, np.array([0.3, -4.0]), pendulum.x_goal, options=opts)
    assert not res.success
    assert "timed out" in res.status


def test_ipopt_solves_too(pendulum):
    opts = CollocationOptions(solver="ipopt", fallback=False)
    res = collocate(pendulum, np.array([2.5, 1.0]), pendulum.x_goal, options=opts)
    assert res.success, res.status
    assert res.solver == "ipopt"


def _defects_and_jacobian(sys_, lay, z):
    from lqrtree.trajopt.defects import defect_pattern as _defect_pattern, segment_defects as _segment_defects
    rows, cols = _defect_pattern(lay)
    parts = [_segment_defects(sys_, X, U, T) for X, U, T in lay.unpack(z)]
    jac = np.zeros((sum(p[0].size for p in parts), lay.size))
    jac[rows, cols] = np.concatenate([p[1].ravel() for p in parts])
    return np.concatenate([p[0].ravel() for p in parts]), jac


def test_defect_jacobian_matches_finite_differences_on_its_declared_pattern():
    # every entry SNOPT is given (the declared pattern) against central differences, for each
    # system and two segments: entries off the pattern are zero by construction
    from lqrtree.systems import get_system
    from lqrtree.trajopt.defects import Layout as _Layout
    for name in ("pendulum", "cart-pole", "compass-gait"):
        sys_ = get_system(name)
        lay = _Layout(sys_.n, sys_.m, [6, 4])
        z = np.random.default_rng(1).normal(scale=0.3, size=lay.size)
        z[lay.T_idx] = [0.8, 0.5]
        d, jac = _defects_and_jacobian(sys_, lay, z)
        fd = np.empty_like(jac)
        for j in range(lay.size):
            e = np.zeros(lay.size)
            e[j] = 1e-6
            fd[:, j] = (_defects_and_jacobian(sys_, lay, z + e)[0] - _defects_and_jacobian(sys_, lay, z - e)[0]) / 2e-6
        np.testing.assert_allclose(jac, fd, atol=1e-7 * np.abs(fd).max())


def test_compiled_defects_are_the_numpy_ones():
    from lqrtree import kernels
    from lqrtree.systems import get_system
    from lqrtree.trajopt.defects import segment_defects as _segment_defects, segment_defects_numpy as _segment_defects_numpy
    if not kernels.available():
        return
    rng = np.random.default_rng(3)
    for name in ("pendulum", "cart-pole", "compass-gait"):
        sys_ = get_system(name)
        X, U = rng.normal(size=(9, sys_.n)), rng.normal(size=(9, sys_.m))
        for a, b in zip(_segment_defects(sys_, X, U, 0.7), _segment_defects_numpy(sys_, X, U, 0.7)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
