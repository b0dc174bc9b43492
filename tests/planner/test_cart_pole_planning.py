"""The cart-pole's planning defaults: connections the other way round the circle, the closed-loop
nominal whose funnel is verified, and a Riccati integration that stays positive definite."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lqrtree.control import tvlqr
from lqrtree.funnels.geometry import ellipsoid_samples
from lqrtree.planner import alternative_starts, consistent_nominal, extend, goal_tree, snapshot
from lqrtree.systems import get_system
from lqrtree.trajopt import collocate
from lqrtree.planner import build_options


@pytest.fixture(scope="module")
def cart_pole():
    return get_system("cart-pole")


@pytest.fixture(scope="module")
def swing(cart_pole):
    """A collocated swing-up from near hanging down to the goal, with its TVLQR."""
    opts = build_options(cart_pole)
    start = np.array([0.3, 0.4, 0.0, 0.0])
    res = None
    for s in [start] + alternative_starts(cart_pole, start, cart_pole.x_goal):
        res = collocate(cart_pole, s, cart_pole.x_goal, options=opts.collocation, rng=np.random.default_rng(0))
        if res.success:
            break
    assert res.success, res.status
    tree = goal_tree(cart_pole, opts, np.random.default_rng(0))
    S_goal, rho_goal = tree.pieces[0].sol.S[0], float(tree.pieces[0].rho[0])
    return res.trajectory, tvlqr(cart_pole, res.trajectory, S_goal), S_goal, rho_goal


def test_alternative_starts_are_the_same_state_a_turn_apart(cart_pole):
    target = cart_pole.x_goal
    start = np.array([0.2, 0.5, 1.0, -2.0])
    alts = alternative_starts(cart_pole, start, target)
    assert len(alts) == 2
    for a in alts:
        np.testing.assert_allclose(cart_pole.wrap(a - start), 0.0, atol=1e-12)
        assert abs(abs(a[1] - start[1]) - 2 * np.pi) < 1e-12
    # the shorter way round first: 0.5 + 2 pi is nearer pi than 0.5 - 2 pi
    assert abs(alts[0][1] - target[1]) < abs(alts[1][1] - target[1])


def test_riccati_stays_positive_definite(swing):
    _, sols, _, _ = swing
    assert np.all(np.isfinite(sols[0].S))
    assert np.linalg.eigvalsh(sols[0].S).min() > 0


def test_closed_loop_nominal_is_consistent_and_ends_inside_the_parent(cart_pole, swing, rng):
    traj, sols, S_goal, rho_goal = swing
    new, rho_end = consistent_nominal(cart_pole, sols, cart_pole.x_goal, S_goal, rho_goal)
    sol, ref = new[0], sols[0]
    # the grid states are a trajectory of the true closed loop (saturated TVLQR about the
    # collocation, nominal and gains linear between grid points): an independent adaptive
    # integration from the same start passes through them to the RK4 grid's accuracy, ten times
    # closer than the collocation solution itself lies
    def closed_loop(t, x):
        g = int(np.clip(np.searchsorted(ref.t, t, side="right") - 1, 0, len(ref.t) - 2))
        a = (t - ref.t[g]) / (ref.t[g + 1] - ref.t[g])
        x0 = (1 - a) * ref.x0[g] + a * ref.x0[g + 1]
        u0 = (1 - a) * ref.u0[g] + a * ref.u0[g + 1]
        K = (1 - a) * ref.K[g] + a * ref.K[g + 1]
        return cart_pole.f(x, cart_pole.saturate(u0 - K @ cart_pole.wrap(x - x0)))
    out = solve_ivp(closed_loop, (ref.t[0], ref.t[-1]), sol.x0[0], t_eval=ref.t, rtol=1e-10, atol=1e-10,
                    max_step=ref.t[1] - ref.t[0])
    err = np.abs(out.y.T - sol.x0).max()
    assert err < 3e-3 and 10 * err < np.abs(sol.x0 - ref.x0).max()
    np.testing.assert_allclose(sol.x0[0], sols[0].x0[0], atol=1e-12)
    assert 0 < rho_end <= rho_goal
    # every state of the shrunk end set lies in the parent's (the goal's) funnel
    X = sol.x0[-1] + ellipsoid_samples(S_goal, rho_end, 2000, rng)
    d = cart_pole.wrap(X - cart_pole.x_goal)
    assert np.all(np.einsum("bi,ij,bj->b", d, S_goal, d) <= rho_goal * (1 + 1e-9))


def test_extension_to_the_goal_succeeds(cart_pole):
    opts = build_options(cart_pole, verifier="sampling")   # a certified funnel, not a large start
    tree = goal_tree(cart_pole, opts, np.random.default_rng(0))
    ext = extend(cart_pole, snapshot(tree), np.array([0.3, 0.4, 0.0, 0.0]), [0, 1], opts)
    assert ext.success, ext.reason
    assert ext.rhos[0][0] > opts.verifier_options.rho_floor
