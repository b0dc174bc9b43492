"""Funnels are tested the only way that matters: states inside them must reach the goal."""
import numpy as np

from lqrtree.control import lqr, tvlqr
from lqrtree.funnels.geometry import ellipsoid_samples
from lqrtree.planner import BuildOptions, goal_tree
from lqrtree.closedloop.simulation import simulate
from lqrtree.trajopt import collocate
from lqrtree.funnels.options import VerifierOptions
from lqrtree.funnels.falsification import end_set_hits, simulation_rho
from lqrtree.funnels.sampling import sampling_rho


def _goal_hold_rate(sys_, tree, n, rng):
    p = tree.pieces[0]
    S, K, x0, u0, rho = p.sol.S[0], p.sol.K[0], p.sol.x0[0], p.sol.u0[0], p.rho[0]
    X = x0 + ellipsoid_samples(S, rho, n, rng)
    pol = lambda t, X: sys_.saturate(u0 - sys_.wrap(X - x0) @ K.T)
    roll = simulate(sys_, pol, X, 6.0, 0.005)
    d = sys_.wrap(roll.x[:, -1] - x0)
    return np.mean(np.linalg.norm(d, axis=1) < 1e-2), rho


def test_goal_region_of_attraction_sampling_is_sound(pendulum, rng):
    tree = goal_tree(pendulum, BuildOptions(verifier="sampling"), rng)
    rate, rho = _goal_hold_rate(pendulum, tree, 400, rng)
    assert rho > 0.1
    assert rate == 1.0


def test_goal_region_of_attraction_simulation_is_sound(pendulum, rng):
    tree = goal_tree(pendulum, BuildOptions(verifier="simulation"), rng)
    rate, rho = _goal_hold_rate(pendulum, tree, 400, rng)
    assert rho > 0.1
    assert rate >= 0.995


def _branch(pendulum):
    res = collocate(pendulum, np.array([2.0, 2.0]), pendulum.x_goal)
    assert res.success
    K, S = lqr(pendulum, pendulum.x_goal, pendulum.u_goal)
    return tvlqr(pendulum, res.trajectory, S)[0]


def _end_in_set_rate(pendulum, sol, rho, rho_f, rng, n=300):
    return np.mean(end_set_hits(pendulum, sol, rho, rho_f, n, rng))


def test_branch_funnel_sampling_verifier(pendulum, rng):
    sol = _branch(pendulum)
    rho_f = 1.0
    rho = sampling_rho(pendulum, sol, rho_f, VerifierOptions(), rng)
    assert rho[-1] == rho_f and np.all(rho > 0)
    assert _end_in_set_rate(pendulum, sol, rho, rho_f, rng) >= 0.99


def test_branch_funnel_simulation_verifier(pendulum, rng):
    sol = _branch(pendulum)
    rho_f = 1.0
    rho = simulation_rho(pendulum, sol, rho_f, VerifierOptions(), rng)
    assert rho[-1] == rho_f and np.all(rho > 0)
    assert _end_in_set_rate(pendulum, sol, rho, rho_f, rng) >= 0.99


def test_sampling_verifier_rejects_an_unstabilisable_branch(pendulum, rng):
    # a controller with no authority cannot keep anything in a shrinking end set: the verifier
    # certifies nothing at the branch's start (rho 0, below the planner's floor), while the same
    # nominal with its TVLQR gains keeps a usable funnel
    sol = _branch(pendulum)
    sol.K[:] = 0.0
    floor = VerifierOptions().rho_floor
    rho = sampling_rho(pendulum, sol, 1e-3, VerifierOptions(), rng)
    good = sampling_rho(pendulum, _branch(pendulum), 1e-3, VerifierOptions(), rng)
    assert rho[0] <= floor < 1e3 * floor < good[0]
    # the funnel the gains earn is no funnel without them: states in it mostly miss the end set
    assert _end_in_set_rate(pendulum, sol, good, 1e-3, rng) < 0.5
