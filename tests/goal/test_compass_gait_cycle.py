"""The compass gait's goal: the limit cycle, its periodic Riccati, and its closed loop — in our
hybrid simulator and inside pydrake's own Simulator with Drake's CompassGait."""
import copy

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lqrtree.goal import CycleGoal
from lqrtree.goal.gait import GaitOptions, find_limit_cycle
from lqrtree.goal.riccati import periodic_tvlqr
from lqrtree.control import jump_matrix
from lqrtree.policy import BatchPolicy
from lqrtree.closedloop.simulation import simulate
from lqrtree.systems import get_system
from lqrtree.tree import Tree

from drake_walker import run_in_drake


@pytest.fixture(scope="module")
def walker():
    return get_system("compass-gait")


@pytest.fixture(scope="module")
def cycle(walker):
    return find_limit_cycle(walker)


@pytest.fixture(scope="module")
def cycle_controller(walker, cycle):
    sol, info = periodic_tvlqr(walker, cycle)
    # an unbounded funnel: this tests the tracking controller, not a certificate
    return Tree(walker, goal=CycleGoal(sol, np.full(len(sol.t), 1e9), None)), sol, info


def test_limit_cycle_is_a_periodic_walking_gait(walker, cycle):
    seg = cycle.trajectory.segments[0]
    opts = GaitOptions()
    np.testing.assert_allclose(seg.x[0], walker.reset(seg.x[-1]), atol=1e-6)       # x1 = CD(xN)
    assert abs(walker.guard(seg.x[-1])) < 1e-6 and walker.guard_active(seg.x[-1])   # heel strike
    assert abs(cycle.step_length - opts.step_length) < 1e-6
    assert abs(cycle.speed - opts.speed) < 1e-6 and abs(cycle.period - opts.step_length / opts.speed) < 1e-6
    assert np.all(np.abs(seg.u) <= walker.torque_limit + 1e-6)
    assert not np.any(walker.fallen(seg.x))
    # no heel strike before the end: where the swing leg is in front, its foot is above ground
    tq = np.linspace(seg.t0, seg.tf, 400)[40:-2]
    xq = seg(tq)[0]
    assert np.all(walker.guard(xq[walker.guard_active(xq)]) > -1e-3)


def test_periodic_riccati_converges_to_a_fixed_point(walker, cycle, cycle_controller):
    # a fixed point of "Riccati backwards over one step, then the jump": an independent adaptive
    # integration of the Riccati equation (the model's Q, R and Jacobians along the gait) from
    # J' S(0) J at the strike back to the start returns S(0) itself
    _, sol, info = cycle_controller
    assert info["converged"] and info["iterations"] < GaitOptions().riccati_max_iter
    seg = cycle.trajectory.segments[0]
    J = jump_matrix(walker, seg.x[-1], seg.u[-1], "saltation", u_plus=seg.u[0])
    Rinv = np.linalg.inv(walker.R)

    def minus_sdot(t, s):
        S = s.reshape(4, 4)
        A, B = walker.jacobians(*seg(t))
        return -(walker.Q - S @ B @ Rinv @ B.T @ S + S @ A + A.T @ S).ravel()
    out = solve_ivp(minus_sdot, (seg.tf, seg.t0), (J.T @ sol.S[0] @ J).ravel(), rtol=1e-10, atol=1e-10)
    S0 = out.y[:, -1].reshape(4, 4)
    assert np.linalg.norm(S0 - sol.S[0]) <= 1e-4 * np.linalg.norm(sol.S[0])
    assert np.all(np.linalg.eigvalsh(sol.S) > 0)


def test_saltation_jump_preserves_the_flow(walker, cycle):
    seg = cycle.trajectory.segments[0]
    J = jump_matrix(walker, seg.x[-1], seg.u[-1], "saltation", u_plus=seg.u[0])
    # the saltation matrix maps the pre-impact vector field onto the post-impact one
    np.testing.assert_allclose(J @ walker.f(seg.x[-1], seg.u[-1]), walker.f(seg.x[0], seg.u[0]), atol=1e-8)


def _walk(walker, tree, x0, steps, period, sigma, n, seed):
    pol = BatchPolicy(tree, relookup=False)
    pol.reset(n)
    pol.start_at(np.zeros(n, dtype=int))
    return simulate(walker, pol, np.tile(x0, (n, 1)), steps * period + 0.2, 0.005, sigma=sigma,
                    rng=np.random.default_rng(seed))


def test_closed_loop_walks_100_steps_without_noise(walker, cycle, cycle_controller):
    tree, sol, _ = cycle_controller
    roll = _walk(walker, tree, sol.x0[0], 100, cycle.period, 0.0, 1, 0)
    assert not roll.fallen[0] and roll.impacts[0] == 100


def test_closed_loop_walks_20_steps_with_noise(walker, cycle, cycle_controller):
    tree, sol, _ = cycle_controller
    roll = _walk(walker, tree, sol.x0[0], 20, cycle.period, 0.05, 20, 1)
    assert not roll.fallen.any()
    assert np.all(roll.impacts >= 20)


def test_impact_time_is_located_to_1e9(walker):
    # open loop, no torque: compare our bisection-located heel strike with an event-located one
    x0 = np.array([0.2, -0.2, -1.2, 0.9])
    roll = simulate(walker, lambda t, X: np.zeros((len(X), 1)), x0[None], 1.0, 0.01)
    assert roll.impacts[0] >= 1
    t_ours = roll.impact_times[0][0]

    def ev(t, x):
        return walker.guard(x) if walker.guard_active(x) else 1.0
    ev.terminal, ev.direction = True, -1
    sol = solve_ivp(lambda t, x: walker.f(x, np.zeros(1)), (0, 1.0), x0, events=ev, rtol=1e-12, atol=1e-12)
    # our integrator is RK4 with 10 ms steps: the located time is exact for that integrator;
    # against the adaptive reference the difference is the integration error, not the root-finding
    assert abs(t_ours - sol.t_events[0][0]) < 1e-6
    # the root-finding itself: the guard at the located crossing of our own step
    from lqrtree.closedloop.simulation import rk4_held
    k = int(t_ours // 0.01)
    xk = roll.x[0, k]
    frac = (t_ours - 0.01 * k) / 0.01
    g_at = walker.guard(rk4_held(walker, xk[None], np.zeros((1, 1)), frac * 0.01))[0]
    g_rate = abs(walker.guard_gradient(xk) @ walker.f(xk, np.zeros(1)))
    assert abs(g_at) / g_rate < 1e-9


def test_controller_inside_drakes_simulator_recovers(walker, cycle, cycle_controller):
    """Drake's own CompassGait and its own impact handling; our controller sees only (t, x)."""
    tree, sol, _ = cycle_controller
    ctrl = tree.controller()
    ctrl.reset()
    x0 = sol.x0[0] + np.array([0.0, 0.0, -0.3, 0.1])      # a velocity perturbation
    x_end, travel = run_in_drake(walker, ctrl, x0, 0.005, 10 * cycle.period)
    steps = travel / cycle.step_length
    assert not walker.fallen(x_end)
    assert steps >= 9.5            # it kept walking, at about the nominal step length
    assert walker.hip_height(x_end) > 0.9
    # and our own hybrid simulator agrees on what happens
    pol_b = BatchPolicy(tree, relookup=False)
    pol_b.reset(1)
    pol_b.start_at(np.zeros(1, dtype=int))
    ours = simulate(walker, pol_b, x0[None], 10 * cycle.period, 0.005)
    assert abs(ours.impacts[0] - steps) < 0.5 and not ours.fallen[0]


def test_cycle_success_counts_steps_and_the_funnel(walker, walker_goal):
    # the goal's own certified core (not an unbounded funnel): 12 steps from the gait end in it
    tree = Tree(walker, goal=walker_goal)
    core_S, c = tree.goal.core
    sol = tree.pieces[0].sol
    roll = _walk(walker, tree, sol.x0[0], 12, walker_goal.cycle.period, 0.0, 1, 0)
    assert tree.goal.success(walker, roll).all()
    assert not tree.goal.success(walker, roll, min_steps=13).any()
    # the same walk with its final state moved off the gait, across the stance-leg velocity:
    # a quarter of the core's level inside still succeeds, four times it does not
    k = int(np.argmin(np.einsum("ki,ki->k", roll.x[0, -1] - sol.x0, roll.x[0, -1] - sol.x0)))
    e = np.array([0.0, 0.0, 0.0, 1.0])
    e /= np.sqrt(e @ core_S[k] @ e)
    for scale, ok in ((0.5, True), (2.0, False)):
        moved = copy.deepcopy(roll)
        moved.x[0, -1] = roll.x[0, -1] + scale * np.sqrt(c) * e
        assert tree.goal.success(walker, moved)[0] == ok, scale


def test_noisy_success_is_walking_gait_like_steps(walker, walker_goal):
    """SPEC §3 with noise: 10 steps without a fall, the last five within 25 % of the gait's
    length; a walk whose steps are cut short fails it, and noise-free success needs the core."""
    from lqrtree.goal.cycle import step_lengths
    tree = Tree(walker, goal=walker_goal)
    sol = tree.pieces[0].sol
    roll = _walk(walker, tree, sol.x0[0], 12, walker_goal.cycle.period, 0.05, 4, 3)
    L = walker.step_length(sol.x0[-1])
    steps = step_lengths(walker, roll)
    assert np.all(np.abs(steps - L) < 0.25 * L) and np.abs(np.median(steps) - L) < 0.05 * L
    assert tree.goal.success(walker, roll, sigma=0.05).all()
    assert not tree.goal.success(walker, roll, sigma=0.05, min_steps=13).any()
    # the same walks with their strikes' pre-impact samples moved to a step of 60 % of the gait's
    short = copy.deepcopy(roll)
    dt = roll.t[1] - roll.t[0]
    for b, times in enumerate(roll.impact_times):
        k = int(np.floor((times[-1] - roll.t[0]) / dt + 1e-9))
        x = short.x[b, k]
        a = np.arcsin(0.6 * L / (2 * walker.l))
        short.x[b, k, :2] = [-a, a]                        # legs at a shorter step, on the guard
    assert not tree.goal.success(walker, short, sigma=0.05).any()


def test_noisy_fixed_point_success_is_the_noise_spread(small_pendulum_tree):
    """A pendulum held at the top by its LQR under sigma = 0.05 succeeds by the noise's stationary
    spread (the certified funnel is no test under noise); one left hanging fails."""
    from lqrtree.evaluation import success, rollouts
    tree = small_pendulum_tree[0]
    top = np.tile([np.pi, 0.0], (20, 1))
    ok = success(tree, rollouts(tree, top, sigma=0.05, seed=1, duration=4.0), 0.05)
    assert ok.mean() >= 0.95
    bottom = np.tile([0.0, 0.0], (5, 1))
    roll = rollouts(tree, bottom, sigma=0.05, seed=1, duration=0.5)      # too short to swing up
    assert not success(tree, roll, 0.05).any()
    S = tree.goal.noise_spread(tree.system, 0.05)
    assert np.all(np.linalg.eigvalsh(S) > 0)
    assert "spread" in tree.goal.success_test(tree.system, 0.05)
    assert tree.goal.success_test(tree.system, 0.0) == "goal funnel"
