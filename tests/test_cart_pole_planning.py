"""The cart-pole's planning defaults: connections the other way round the circle, the closed-loop
nominal whose funnel is verified, and a Riccati integration that stays positive definite."""
import numpy as np
import pytest

from lqrtree.control import tvlqr
from lqrtree.funnel import ellipsoid_samples
from lqrtree.planner import alternative_starts, consistent_nominal, extend, goal_tree, _snapshot
from lqrtree.systems import get_system
from lqrtree.trajopt import collocate


@pytest.fixture(scope="module")
def cart_pole():
    return get_system("cart-pole")


@pytest.fixture(scope="module")
def swing(cart_pole):
    """A collocated swing-up from near hanging down to the goal, with its TVLQR."""
    opts = cart_pole.build_options()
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
    sol = new[0]
    # the grid states are a trajectory of the true dynamics: no drift for the verifier to see
    np.testing.assert_allclose(sol.xd0, cart_pole.f(sol.x0, sol.u0), atol=1e-9)
    np.testing.assert_allclose(sol.x0[0], sols[0].x0[0], atol=1e-12)
    assert 0 < rho_end <= rho_goal
    # every state of the shrunk end set lies in the parent's (the goal's) funnel
    X = sol.x0[-1] + ellipsoid_samples(S_goal, rho_end, 2000, rng)
    d = cart_pole.wrap(X - cart_pole.x_goal)
    assert np.all(np.einsum("bi,ij,bj->b", d, S_goal, d) <= rho_goal * (1 + 1e-9))


def test_extension_to_the_goal_succeeds(cart_pole):
    opts = cart_pole.build_options(verifier="sampling")   # a certified funnel, not a large start
    tree = goal_tree(cart_pole, opts, np.random.default_rng(0))
    ext = extend(cart_pole, *_snapshot(tree), np.array([0.3, 0.4, 0.0, 0.0]), [0, 1], opts)
    assert ext.success, ext.reason
    assert ext.rhos[0][0] > opts.verifier_options.rho_floor
