"""The simulation verifier as Reist & Tedrake: funnels that start large and are falsified by the
tree's own rollouts. What it claims must be what its policy does."""
import numpy as np
import pytest

from lqrtree.evaluation import evaluate
from lqrtree.planner import BuildOptions, build, goal_tree
from lqrtree.closedloop.simulation import simulate
from lqrtree.funnels.geometry import ellipsoid_samples
from lqrtree.systems import get_system
from lqrtree.planner import build_options


@pytest.fixture(scope="module")
def cart_pole():
    return get_system("cart-pole")


def test_goal_region_by_simulation_is_not_cut_short_by_a_slow_mode(cart_pole):
    # the balancing LQR's slowest pair (-0.53 1/s) needs more than the 5 s horizon to converge;
    # the level must not collapse to nothing, and must hold at least the Lyapunov certificate's
    sim = goal_tree(cart_pole, BuildOptions(verifier="simulation"), np.random.default_rng(0))
    lyap = goal_tree(cart_pole, BuildOptions(verifier="sampling"), np.random.default_rng(0))
    rho = sim.pieces[0].rho[0]
    assert rho >= lyap.pieces[0].rho[0] > 0
    p = sim.pieces[0]
    S, K, x0, u0 = p.sol.S[0], p.sol.K[0], p.sol.x0[0], p.sol.u0[0]
    rng = np.random.default_rng(1)
    X = x0 + ellipsoid_samples(S, rho, 300, rng)
    roll = simulate(cart_pole, lambda t, X: cart_pole.saturate(u0 - cart_pole.wrap(X - x0) @ K.T),
                    X, 25.0, 0.01)
    d = cart_pole.wrap(roll.x[:, -1] - x0)
    assert np.mean(np.linalg.norm(d, axis=1) < 1e-2) >= 0.99


def test_exclude_removes_a_state_from_every_branch_but_not_from_the_goal(small_pendulum_tree):
    tree, _, _ = small_pendulum_tree
    import copy
    tree = copy.deepcopy(tree)
    fl = tree.flat()
    branch_rows = np.nonzero(fl.piece > 0)[0]
    r = branch_rows[len(branch_rows) // 2]
    x = fl.x0[r] + 0.3 * ellipsoid_samples(fl.form[r], fl.rho[r], 1, np.random.default_rng(2))[0]
    goal_rho = tree.pieces[0].rho.copy()
    assert r in tree.containing(x)
    n = tree.exclude(x)
    assert n >= 1
    fl = tree.flat()
    held = tree.containing(x)
    assert not np.any(fl.piece[held] > 0)
    np.testing.assert_array_equal(tree.pieces[0].rho, goal_rho)


def test_a_falsified_cart_pole_tree_does_what_it_claims(cart_pole):
    opts = build_options(cart_pole, max_iter=60, seed=2)
    assert opts.verifier == "simulation" and opts.tree_falsification
    tree, rep = build(cart_pole, opts)
    assert rep.converged and rep.samples_inside >= 60 and tree.by_cost
    # the large funnels were tested on the region only: beyond it they claim nothing
    far = np.array([8.0, np.pi, 0.0, 0.0])
    assert len(tree.containing(far)) > 0 and not tree.contains(far)
    assert tree.contains(cart_pole.x_goal)
    ev = evaluate(tree, 200, 5)
    assert ev["in_funnel_fraction"] > 0.9
    assert ev["in_funnel_success_fraction"] >= 0.95
    assert ev["success_fraction"] >= ev["root_only_success_fraction"] + 0.3
