"""The tree policy in closed loop."""
from dataclasses import fields

import numpy as np
import pytest

from lqrtree import kernels
from lqrtree.evaluation import evaluate, success, rollouts
from lqrtree.funnels.geometry import ellipsoid_samples
from lqrtree.planner import build
from lqrtree.policy import BatchPolicy
from lqrtree.planner import build_options


def test_states_inside_funnels_reach_the_goal(small_pendulum_tree, rng):
    tree, _, _ = small_pendulum_tree
    X = []
    for p in tree.pieces[1:]:
        for k in rng.integers(0, len(p.sol.t), size=10):
            X.append(p.sol.x0[k] + ellipsoid_samples(p.sol.S[k], p.rho[k], 1, rng)[0])
    X = np.array(X)
    assert all(tree.contains(x) for x in X)
    ok = success(tree, rollouts(tree, X))
    assert ok.mean() >= 0.99


def test_single_controller_agrees_with_batch(small_pendulum_tree, rng):
    # the fast single-state path and the vectorised policy make the same decisions all along
    tree, _, _ = small_pendulum_tree
    sys_ = tree.system
    X = sys_.eval_region.sample(rng, 6)
    batch = BatchPolicy(tree)
    batch.reset(len(X))
    ctrls = [tree.controller() for _ in X]
    xb = X.copy()
    for k in range(400):
        t = 0.01 * k
        ub = batch(t, xb)
        us = np.array([c(t, x) for c, x in zip(ctrls, xb)])
        np.testing.assert_allclose(us, ub, atol=1e-9)
        xb = xb + 0.01 * sys_.f(xb, ub)


def test_controller_runs_in_an_outside_loop(small_pendulum_tree):
    # an outside simulator that only hands (t, x), at its own sample times
    tree, _, _ = small_pendulum_tree
    sys_ = tree.system
    ctrl = tree.controller()
    ctrl.reset()
    x = tree.pieces[1].sol.x0[0].copy()
    t, dt = 0.0, 0.003
    for _ in range(int(12 / dt)):
        u = ctrl(t, x)
        x = x + dt * sys_.f(x, u)       # explicit Euler: not the integrator the tree was built with
        t += dt
    assert np.linalg.norm(sys_.wrap(x - sys_.x_goal)) < 0.05


def test_root_only_is_the_goal_lqr(small_pendulum_tree):
    tree, _, _ = small_pendulum_tree
    root = tree.controller(root_only=True)
    goal = tree.pieces[0]
    x = np.array([np.pi + 0.05, -0.1])
    u = root(0.0, x)
    np.testing.assert_allclose(u, goal.sol.u0[0] - goal.sol.K[0] @ (x - goal.sol.x0[0]))


def test_tree_beats_root_only(small_pendulum_tree):
    tree, _, _ = small_pendulum_tree
    res = evaluate(tree, 150, seed=5)
    assert res["success_fraction"] > res["root_only_success_fraction"] + 0.2
    assert res["in_funnel_success_fraction"] >= 0.98


def _all_arrays(tree):
    fl = tree.flat()
    table = np.array([[p.node, p.next_piece, p.next_index, p.impact, p.stationary] for p in tree.pieces])
    return dict({f.name: getattr(fl, f.name) for f in fields(fl)}, piece_table=table)


def _assert_same(a, b):
    fa, fb = _all_arrays(a), _all_arrays(b)
    assert set(fa) == set(fb)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_same_seed_same_tree(pendulum):
    a, _ = build(pendulum, build_options(pendulum, max_iter=8, seed=11))
    b, _ = build(pendulum, build_options(pendulum, max_iter=8, seed=11))
    c, _ = build(pendulum, build_options(pendulum, max_iter=8, seed=12))
    assert a.n_nodes >= 2
    _assert_same(a, b)                                  # every array, bit for bit
    fa, fc = a.flat(), c.flat()
    assert fa.x0.shape != fc.x0.shape or not np.array_equal(fa.x0, fc.x0)


def test_same_seed_same_cart_pole_tree():
    # beyond the pendulum: the cart-pole's falsifying build (rollouts of the whole tree, the
    # other winding tried) is as reproducible
    from lqrtree.systems import get_system
    cp = get_system("cart-pole")
    a, ra = build(cp, build_options(cp, max_iter=3, max_samples=6, seed=4))
    b, rb = build(cp, build_options(cp, max_iter=3, max_samples=6, seed=4))
    assert a.n_nodes >= 2 and ra.samples == rb.samples
    _assert_same(a, b)


needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba off (not installed or LQRTREE_NUMBA=0)")


def _numpy_policy(monkeypatch, make):
    """``make()`` with numba off (as LQRTREE_NUMBA=0): the policy's numpy paths."""
    with monkeypatch.context() as m:
        m.setattr(kernels.core, "numba", None)
        return make()


@needs_numba
def test_compiled_lookup_picks_the_numpy_rows(small_pendulum_tree, monkeypatch):
    # many states inside funnels (drawn in random rows' ellipsoids, so often in several at once)
    # and outside all of them: the compiled one-state look-up returns the numpy look-up's row
    tree, _, _ = small_pendulum_tree
    fl, rng = tree.flat(), np.random.default_rng(7)
    rows = rng.choice(np.nonzero(fl.rho > 0)[0], 400)
    inside = np.array([fl.x0[r] + ellipsoid_samples(fl.form[r], fl.rho[r], 1, rng)[0] for r in rows])
    X = np.concatenate([inside, tree.system.eval_region.sample(rng, 300),
                        rng.uniform([-12, -30], [12, 30], (300, 2))])
    held = np.array([len(tree.containing(x)) > 0 for x in X])
    assert held.sum() > 400 and (~held).sum() > 150
    by_cost = tree.copy()
    by_cost.by_cost = True
    for tr, root_only in ((tree, False), (tree, True), (by_cost, False)):
        fast = BatchPolicy(tr, root_only=root_only)
        slow = _numpy_policy(monkeypatch, lambda: BatchPolicy(tr, root_only=root_only))
        assert fast.fast.row is not None and slow.fast.row is None
        got = np.array([fast.lookup(x[None])[0] for x in X])
        want = np.array([slow.lookup(x[None])[0] for x in X])
        np.testing.assert_array_equal(got, want)
        if root_only:
            assert np.all(fl.piece[got] == 0)
        else:
            assert len(np.unique(got)) > 50


@needs_numba
def test_compiled_controller_gives_the_numpy_inputs(small_pendulum_tree, monkeypatch):
    # closed loops with pushes (so hand-overs, funnels left and looked up again): the compiled
    # call and the numpy one give the same inputs and follow the same pieces all along
    tree, _, _ = small_pendulum_tree
    sys_, rng = tree.system, np.random.default_rng(11)
    dt = sys_.control_dt
    pieces, relooks = set(), 0
    for x in sys_.eval_region.sample(rng, 5):
        fast = tree.controller()
        slow = _numpy_policy(monkeypatch, tree.controller)
        assert fast._step is not None and slow._step is None
        for k in range(2500):
            if k % 400 == 399:
                x = x + rng.normal(0, [0.4, 1.5])            # a push
            t = k * dt
            uf, us = fast(t, x), slow(t, x)
            assert uf.shape == (sys_.m,) and fast.piece == slow.piece, k
            np.testing.assert_allclose(uf, us, rtol=0, atol=1e-12)
            relooks += fast._last_lookup == t
            pieces.add(fast.piece)
            x = x + dt * sys_.f(x, uf)
    # every piece of the tree was tracked (hand-overs exercised; the fixture tree has 5 pieces
    # since the pendulum builds without the IPOPT fall-back, more before) and re-looked-up
    assert len(pieces) == len(tree.pieces) >= 5 and relooks > 0
    # an outside loop that samples seldom (0.25 s): several hand-overs within one call
    for x in sys_.eval_region.sample(rng, 3):
        fast = tree.controller()
        slow = _numpy_policy(monkeypatch, tree.controller)
        for k in range(40):
            uf, us = fast(0.25 * k, x), slow(0.25 * k, x)
            assert fast.piece == slow.piece, k
            np.testing.assert_allclose(uf, us, rtol=0, atol=1e-12)
            for _ in range(125):
                x = x + dt * sys_.f(x, uf)
