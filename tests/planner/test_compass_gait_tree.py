"""The walker's tree: the cycle's certified funnel, admissible states, impact timing, and a small
tree grown around the gait whose funnels keep their promise."""
import numpy as np
import pytest

from lqrtree.control import GridSolution
from lqrtree.funnels.return_map import return_map_ok
from lqrtree.funnels.geometry import ellipsoid_samples
from lqrtree.policy import BatchPolicy
from lqrtree.closedloop.simulation import simulate
from lqrtree.systems import get_system
from lqrtree.funnels.options import VerifierOptions
from lqrtree.planner import build_options
from lqrtree.tree import Tree


@pytest.fixture(scope="module")
def walker():
    return get_system("compass-gait")


@pytest.fixture(scope="module")
def goal(walker_goal):
    return walker_goal


def test_region_holds_the_gait_with_specs_margins(walker, goal):
    cycle, shaped = goal.cycle, goal.funnel
    x = cycle.trajectory.segments[0].x
    lo, hi = walker.sample_region.low, walker.sample_region.high
    assert np.all(x.min(0) - [0.2, 0.2, 1.5, 1.5] >= lo - 1e-9)
    assert np.all(x.max(0) + [0.2, 0.2, 1.5, 1.5] <= hi + 1e-9)
    # the tube's polyline lies on the gait, and every state within SPEC's margins of it is inside
    x = shaped.x0                    # the gait on its fine grid (the knots are sparser)
    d = np.abs(walker.CYCLE_POINTS[:, None, :] - x[None]).max(-1).min(1)
    assert d.max() < 1e-3
    rng = np.random.default_rng(3)
    k = rng.integers(0, len(x), 500)
    near = x[k] + rng.uniform(-1, 1, (500, 4)) * [0.19, 0.19, 1.45, 1.45]
    assert walker.sample_region.contains(near).all()
    far = x[k] + np.sign(rng.uniform(-1, 1, (500, 4))) * [0.5, 0.5, 3.0, 3.0]
    assert not walker.sample_region.contains(far).any()


def test_only_admissible_states_are_drawn(walker):
    X = walker.sample_states(walker.eval_region, np.random.default_rng(0), 2000)
    assert len(X) == 2000 and walker.admissible(X).all()
    below = np.array([-0.1, 0.2, 0.0, 0.0])          # swing in front, toe under the ground
    assert walker.guard_active(below) and walker.guard(below) < 0 and not walker.admissible(below)


def test_policy_restarts_its_clock_at_the_strike_not_the_sample(walker, goal):
    shaped = goal.funnel
    tree = Tree(walker, goal=goal)
    pol = BatchPolicy(tree, relookup=False)
    pol.reset(1)
    pol.start_at(np.array([60]))
    x0 = shaped.x0[60:61].copy()
    dt = 0.001
    roll = simulate(walker, pol, x0, 0.6, dt)
    t_imp = roll.impact_times[0][0]
    assert roll.impacts[0] == 1
    # the clock after the strike reads the time since the strike (to well under one sample)
    clock = roll.t[-1] + pol.offset[0]
    assert abs(clock - (roll.t[-1] - t_imp)) < 0.05 * dt


def test_cycle_core_is_certified_and_the_basin_walks_into_it(walker, goal):
    core_S, c = goal.core
    info = goal.info
    assert info["funnel"]["verifier"] == "return-map sampling" and info["funnel"]["level"] == c
    assert 1e-3 < c < 1.0
    shaped = GridSolution(goal.funnel.t, goal.funnel.x0, goal.funnel.u0, goal.funnel.xd0, core_S,
                          np.zeros_like(core_S), goal.funnel.K)
    ok, rep = return_map_ok(walker, shaped, c, VerifierOptions(), np.random.default_rng(123))
    assert ok, rep
    # the basin is larger than the core: it holds states within a few hundredths of the margins
    b = info["basin"]["level"]
    assert goal.rho.min() == b > 1e-3 and goal.rho.max() <= 0.02
    tree = Tree(walker, goal=goal)
    probe = goal.funnel.x0[::10] + 0.02 * walker.REGION_MARGIN * np.array([1, -1, 1, -1])
    assert all(tree.contains(x) for x in probe)
    # soundness: states drawn inside the basin at random times walk 10 steps and end in the core
    rng = np.random.default_rng(5)
    k = rng.integers(0, len(goal.funnel.t) - 1, 150)
    X = np.stack([goal.funnel.x0[j] + ellipsoid_samples(goal.funnel.S[j], goal.rho[j], 1, rng)[0] for j in k])
    keep = walker.admissible(X)
    X, k = X[keep], k[keep]
    pol = BatchPolicy(tree)
    pol.reset(len(X))
    pol.start_at(k)
    roll = simulate(walker, pol, X, 9.5, walker.control_dt)
    assert tree.goal.success(walker, roll).mean() >= 0.99
    # the core is much thinner than the basin right after the strike (where success is judged, a
    # state in the basin may not have converged yet)
    x_out = goal.funnel.x0[0] + np.sqrt(0.5 * b) * walker.REGION_MARGIN * np.array([1, 0, 0, 0])
    d = x_out - goal.funnel.x0[0]
    assert d @ core_S[0] @ d > c and tree.contains(x_out)


def test_tree_file_keeps_the_goals_core(walker, goal, tmp_path):
    import lqrtree
    tree = Tree(walker, goal=goal)
    tree.save(tmp_path / "t.npz")
    back = lqrtree.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.goal.core[0], goal.core[0])
    assert back.goal.core[1] == goal.core[1] and "goal_core_level" not in back.meta


@pytest.fixture(scope="module")
def small_tree(walker, goal):
    from lqrtree.planner import build
    opts = build_options(walker, verifier="sampling", max_iter=12, max_samples=30, seed=1)
    tree, rep = build(walker, opts, goal=goal)
    return tree, rep


def test_small_walker_tree_round_trips_and_keeps_its_promise(small_tree, walker, tmp_path):
    import lqrtree
    tree, rep = small_tree
    assert rep.nodes == tree.n_nodes >= 2 and rep.samples >= 12
    assert tree.goal.info["funnel"]["verifier"] == "return-map sampling"
    path = tmp_path / "tree.npz"
    tree.save(str(path))
    back = lqrtree.load(str(path))
    np.testing.assert_array_equal(back.flat().rho, tree.flat().rho)
    # every planned strike is a downward crossing of the guard, as the simulator's (and a foot's),
    # with the swing leg in front (a real strike, not the walker stepping backwards)
    for p in tree.pieces:
        if p.impact:
            assert walker.guard_gradient(p.sol.x0[-1]) @ p.sol.xd0[-1] <= -0.1 + 1e-3
            assert p.sol.x0[-1, 1] - p.sol.x0[-1, 0] >= 0.05 - 1e-6 and walker.guard_active(p.sol.x0[-1])
    # states drawn inside every funnel of the tree (random rows) walk 10 steps into the cycle
    from lqrtree.evaluation import funnel_states, rollouts, success
    X = funnel_states(tree, np.random.default_rng(3), 100)
    assert walker.admissible(X).all() and all(tree.contains(x) for x in X)
    ok = success(tree, rollouts(tree, X))
    assert ok.mean() >= 0.98


def test_compiled_walker_policy_is_the_numpy_one(small_tree, walker, monkeypatch):
    """The walker's batched call, compiled (strikes seen by the model's kernels, kernels.batch_law),
    gives the numpy Tracker's inputs, strikes and falls: from region states (entries by
    simulation, unexpected strikes, re-look-ups) and with noise (pushes out of funnels)."""
    from lqrtree import kernels
    from lqrtree.evaluation import rollouts
    tree, _ = small_tree
    X0 = walker.sample_states(walker.eval_region, np.random.default_rng(8), 12)
    assert BatchPolicy(tree).fast.batched
    fast = [rollouts(tree, X0, duration=1.5), rollouts(tree, X0, duration=1.5, sigma=0.3, seed=2)]
    with monkeypatch.context() as m:
        m.setattr(kernels, "available", lambda: False)
        assert not BatchPolicy(tree).fast.batched
        slow = [rollouts(tree, X0, duration=1.5), rollouts(tree, X0, duration=1.5, sigma=0.3, seed=2)]
    assert sum(r.impacts.sum() for r in fast) >= 12
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a.impacts, b.impacts)
        np.testing.assert_array_equal(a.fallen, b.fallen)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-8)
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-8)


def test_a_foot_below_the_ground_is_in_no_funnel(small_tree, walker):
    """The ellipsoids of a pre-impact piece reach across the guard; the states beyond it (swing
    foot below the ground in front) cannot occur, and the tree claims none of them."""
    tree, _ = small_tree
    fl = tree.flat()
    rng = np.random.default_rng(5)
    pre = [i for i, p in enumerate(tree.pieces) if p.impact and p.node != 0]
    assert pre
    X = np.concatenate([fl.x0[fl.offsets[i + 1] - 2]
                        + ellipsoid_samples(fl.form[fl.offsets[i + 1] - 2],
                                            fl.rho[fl.offsets[i + 1] - 2], 200, rng) for i in pre])
    beyond = ~walker.admissible(X)
    assert beyond.sum() >= 20          # near the strike, a good share of each ellipsoid is past it
    assert not any(tree.contains(x) for x in X[beyond])
    assert all(len(tree.containing(x)) > 0 for x in X[beyond])   # the bare ellipsoids do hold them


def test_single_state_controller_matches_the_batch_policy_on_a_walker(small_tree, walker):
    tree, _ = small_tree
    from lqrtree.policy import BatchPolicy
    ctrl = tree.controller()
    pol = BatchPolicy(tree)
    x = tree.pieces[0].sol.x0[30] + np.array([0.002, -0.001, 0.02, 0.01])
    ctrl.reset(); pol.reset(1)
    dt = walker.control_dt
    from lqrtree.closedloop.simulation import step_hybrid
    xs = x.copy()
    for k in range(1200):                    # through at least one heel strike
        u1 = ctrl(k * dt, xs)
        u2 = pol(k * dt, xs[None])[0]
        assert np.allclose(u1, u2, atol=1e-9), k
        xs = step_hybrid(walker, xs[None], u1[None], dt)[0][0]


def test_states_in_no_funnel_follow_the_funnel_of_least_v_over_rho(small_tree, walker):
    tree, _ = small_tree
    from lqrtree.policy import BatchPolicy
    pol = BatchPolicy(tree)
    X = walker.sample_states(walker.eval_region, np.random.default_rng(9), 200)
    outside = np.array([not tree.contains(x) for x in X])
    assert outside.sum() > 100
    rows = pol.lookup(X[outside])
    fl = tree.flat()
    for x, r in zip(X[outside], rows):
        ratio = tree.values(x) / np.where(fl.rho > 0, fl.rho, np.nan)
        assert ratio[r] == np.nanmin(ratio)
    root = BatchPolicy(tree, root_only=True).lookup(X[outside])
    assert all(tree.pieces[p].node == 0 for p in fl.piece[root])


def test_a_walker_extension_tries_each_lead_once_before_it_fails(walker, goal, monkeypatch):
    from lqrtree import planner
    from lqrtree.trajopt import CollocationResult
    shaped = goal.funnel
    tree = Tree(walker, goal=goal)
    snap = planner.snapshot(tree)
    targets = []

    def failing(sys, x_start, x_end, **kw):
        targets.append(np.array(x_end))
        return CollocationResult(False, None, status="snopt: infeasible")
    monkeypatch.setattr(planner.hybrid, "collocate", failing)
    opts = build_options(walker)
    x_s = shaped.x0[20] + np.array([0.03, 0.0, 0.4, 0.2])
    ext = planner.extend(walker, snap, x_s, [0, 1], opts)
    assert not ext.success and ext.reason.startswith("collocation failed")
    assert len(targets) == len(opts.walker.leads_s) >= 2
    # each lead plans onto a different point of the gait, further along it
    fl = tree.flat()
    rows = [int(np.argmin(np.abs(fl.x0 - x).sum(1))) for x in targets]
    assert len(set(rows)) == len(rows)


def test_legs_passing_at_mid_stance_are_not_a_strike(walker):
    # legs crossing, each moving as much as the other, trade their angles between two samples
    prev, now = np.array([0.054, 0.046, -2.0, 1.5]), np.array([0.046, 0.054, -2.0, 1.5])
    assert not walker.impact_detected(prev, now)
    # a heel strike: swing foot in front before, behind after (the legs relabelled)
    pre = np.array([-0.176, 0.176, 3.6, 1.1])
    assert walker.impact_detected(pre, walker.reset(pre))


def test_sos_jump_bound_holds_and_is_tight_through_the_strike(walker, goal):
    """The SoS bound on the post-impact V over the guard states of the cycle's last pre-impact
    slice: never below what the true reset gives on many such states, and close to their max."""
    from lqrtree.funnels.geometry import boundary_points, unit_directions
    from lqrtree.funnels.sos import sos_jump_bound
    S, x0 = goal.core[0], goal.funnel.x0
    opt = VerifierOptions()
    rng = np.random.default_rng(0)
    k = len(x0) - 1
    a = walker.guard_gradient(x0[k])
    assert abs(walker.guard(x0[k])) < 1e-9
    Sinv_a = np.linalg.solve(S[k], a)
    for c in (1e-3, 1e-2):
        gam = sos_jump_bound(walker, x0[k], S[k], c, x0[0], S[0], opt)
        Z = np.concatenate([boundary_points(S[k], c, unit_directions(4, 4000, rng)),
                            ellipsoid_samples(S[k], c, 2000, rng)])
        Z = Z - np.outer(Z @ a, Sinv_a) / (a @ Sinv_a)      # S-orthogonal projection onto the guard
        X = x0[k] + Z
        assert np.abs(walker.guard(X)).max() < 1e-12
        assert np.einsum("bi,ij,bj->b", Z, S[k], Z).max() <= c * (1 + 1e-9)
        d = walker.reset(X) - x0[0]
        V = np.einsum("bi,ij,bj->b", d, S[0], d)
        assert V.max() <= gam * (1 + 1e-6)
        assert gam <= 1.05 * V.max()
    # a slice that the guard does not cross: no state of it strikes there
    assert sos_jump_bound(walker, x0[len(x0) // 2], S[len(x0) // 2], 1e-3, x0[0], S[0], opt) == 0.0


@pytest.mark.slow           # 240 s on a 2-core machine: 85 return maps by scipy's DOP853 at 1e-11
def test_sos_certifies_the_cycles_return_map_at_the_core_level(walker, goal):
    """The core's post-impact slice on the guard, through one step of the continuous closed loop
    and the strike: the SoS bound on V over its image is below the core's level, and the true
    return map from states on the slice's boundary stays below the bound."""
    from lqrtree.funnels.geometry import boundary_points, unit_directions
    from lqrtree.funnels.return_map import return_map, return_map_taylor
    from lqrtree.funnels.sos import sos_jump_bound
    sol, (S, c) = goal.funnel, goal.core
    x0 = sol.x0[0]
    P0, J, H = return_map_taylor(walker, sol)
    assert np.abs(P0 - x0).max() < 1e-5                      # the gait is the map's fixed point
    assert np.abs(np.linalg.eigvals(J)).max() < 0.7           # and it attracts
    gam = sos_jump_bound(walker, x0, S[0], c, x0, S[0], VerifierOptions(), taylor=(P0, J, H))
    assert gam < c
    a = walker.guard_gradient(x0)
    Z = boundary_points(S[0], c, unit_directions(4, 12, np.random.default_rng(2)))
    Z = Z - np.outer(Z @ a, np.linalg.solve(S[0], a)) / (a @ np.linalg.solve(S[0], a))
    d = return_map(walker, sol, x0 + Z) - x0
    assert np.einsum("bi,ij,bj->b", d, S[0], d).max() <= gam


def test_impact_check_rejects_a_funnel_too_large_for_the_strike(small_tree, walker):
    """A branch's piece that ends at a heel strike: its verified funnel, run through the real
    impact (states just before the strike, the reset map, the controller's own strike handling),
    lands in the next piece's funnel; the same piece claiming three times its level does not."""
    from lqrtree.funnels.hybrid import impact_window_ok
    tree, _ = small_tree
    pre = [p for p in tree.pieces if p.impact and p.node > 0]
    assert pre, "the small tree has no branch through a strike"
    A = pre[0]
    B = tree.pieces[A.next_piece]
    vo = VerifierOptions()
    assert impact_window_ok(walker, A.sol, A.rho, B.sol, B.rho, vo, np.random.default_rng(0))
    assert not impact_window_ok(walker, A.sol, 3.0 * A.rho, B.sol, B.rho, vo, np.random.default_rng(0))


def test_the_chain_keeps_the_goal_and_the_path_down_to_it(walker, small_tree):
    tree, _ = small_tree
    fl = tree.flat()
    last = len(fl.t) - 1                       # the newest branch's last row
    sub, r = tree.down_from(last)
    np.testing.assert_array_equal(sub.flat().x0[r], fl.x0[last])
    goal_pieces = sum(p.node == 0 for p in tree.pieces)
    assert sum(p.node == 0 for p in sub.pieces) == goal_pieces
    # every piece of the sub-tree hands over inside it, and its branch pieces lead to the goal
    for p in sub.pieces:
        assert 0 <= p.next_piece < len(sub.pieces)


def test_a_lead_past_a_branchs_end_goes_on_along_its_parent(walker, small_tree):
    from lqrtree import planner
    tree, _ = small_tree
    links = planner.snapshot(tree).links
    fl = tree.flat()
    # the last row of a branch's last piece (it hands over to its parent without a strike)
    last = [i for i, p in enumerate(tree.pieces) if p.node > 0 and p.next_piece >= 0
            and tree.pieces[p.next_piece].node != p.node]
    assert last
    i = last[0]
    p = tree.pieces[i]
    row = int(fl.offsets[i + 1]) - 1
    target, path, impacts = planner.advance(links, row, 0.2, max_impacts=2)
    parent_row = int(fl.offsets[p.next_piece]) + p.next_index
    assert fl.piece[target] != i and target != row
    assert path[0][0] == (row, row) and path[0][1][0] == parent_row
    # the guess runs through the hand-over as one continuous segment per mode
    guess = planner.tree_guess(walker, links, path, fl.x0[row])
    assert len(guess.segments) == impacts + 1
    assert np.all(np.diff(guess.segments[0].t) > 0)


def test_states_in_no_funnel_enter_by_simulation_and_walk_as_their_test_rollout_did(small_tree, walker):
    """Entry by simulation (lqrtree.policy.entry): a state that no funnel holds follows the first nearest
    candidate whose model rollout walked into the gait's basin; without noise the closed loop
    repeats that rollout, so such states walk into the gait, and the rule recovers at least the
    states that the nearest funnel recovers."""
    tree, _ = small_tree
    from lqrtree.evaluation import success, rollouts
    X = walker.sample_states(walker.eval_region, np.random.default_rng(11), 120)
    X = X[[not tree.contains(x) for x in X]][:60]
    pol = BatchPolicy(tree)
    assert pol.entry and not BatchPolicy(tree, relookup=False).entry
    pol.reset(len(X))
    rows, found = pol.chooser.choose(pol, X, 0.0)
    ok = success(tree, rollouts(tree, X))
    ok_nearest = success(tree, rollouts(tree, X, entry=False))
    assert found.sum() >= 3
    assert ok[found].all()
    assert ok.sum() >= ok_nearest.sum()
    # the single-state controller makes the same choice and gives the same inputs
    i = int(np.nonzero(found)[0][0])
    ctrl, one = tree.controller(), BatchPolicy(tree)
    ctrl.reset(); one.reset(1)
    from lqrtree.closedloop.simulation import step_hybrid
    xs = X[i].copy()
    dt = walker.control_dt
    for k in range(300):
        u1 = ctrl(k * dt, xs)
        u2 = one(k * dt, xs[None])[0]
        assert np.allclose(u1, u2, atol=1e-9), k
        xs = step_hybrid(walker, xs[None], u1[None], dt)[0][0]
    assert one.chosen[0] and one.committed[0]


def test_entry_in_groups_finds_what_the_whole_search_finds(small_tree, walker):
    """Candidates rolled out nearest first, a group at a time until one walks, find a walking
    candidate for exactly the states that all candidates at once find (each rollout is the same
    wherever it runs); the candidates are each piece's row of least V/rho, nearest piece first."""
    from lqrtree.policy.entry import EntryOptions, candidates, choose
    tree, _ = small_tree
    X = walker.sample_states(walker.eval_region, np.random.default_rng(12), 120)
    X = X[[not tree.contains(x) for x in X]][:40]
    pol = BatchPolicy(tree)
    pol.reset(len(X))
    fl, rows = pol.fl, np.nonzero(pol.allowed)[0]
    C = candidates(pol, X, 256)
    for x, c in zip(X, C):
        d = walker.wrap(x - fl.x0[rows])
        ratio = np.einsum("ki,kij,kj->k", d, fl.form[rows], d) / fl.rho[rows]
        order = np.argsort(ratio, kind="stable")
        _, first = np.unique(fl.piece[rows][order], return_index=True)
        np.testing.assert_array_equal(c, rows[order[np.sort(first)]])
    whole = choose(pol, X, 0.0, EntryOptions(group=0))
    staged = choose(pol, X, 0.0, EntryOptions(group=1))
    assert whole[1].sum() >= 3 and C.shape[1] >= 4
    np.testing.assert_array_equal(staged[1], whole[1])
    rank = {(i, r): k for i, c in enumerate(candidates(pol, X, 256, (-0.15, 0.15))) for k, r in enumerate(c)}
    assert all(rank[i, staged[0][i]] <= rank[i, whole[0][i]] for i in np.nonzero(whole[1])[0])


def test_compiled_controller_gives_the_numpy_inputs_on_a_walker(small_tree, walker, monkeypatch):
    # through heel strikes (re-synchronised clocks, the feed-forward lead) from the gait and from
    # states in branch funnels: the compiled and the numpy calls agree
    from lqrtree import kernels
    from lqrtree.evaluation import funnel_states
    from lqrtree.closedloop.simulation import step_hybrid
    if not kernels.available():
        pytest.skip("numba off (not installed or LQRTREE_NUMBA=0)")
    tree, _ = small_tree
    X = np.concatenate([tree.pieces[0].sol.x0[30:31] + [0.002, -0.001, 0.02, 0.01],
                        funnel_states(tree, np.random.default_rng(4), 3)])
    dt, strikes, pieces = walker.control_dt, 0, set()
    for x in X:
        fast = tree.controller()
        with monkeypatch.context() as m:
            m.setattr(kernels.core, "numba", None)
            slow = tree.controller()
        assert fast._step is not None and slow._step is None
        for k in range(900):
            uf, us = fast(k * dt, x), slow(k * dt, x)
            assert fast.piece == slow.piece, k
            np.testing.assert_allclose(uf, us, rtol=0, atol=1e-12)
            pieces.add(fast.piece)
            x, hit = step_hybrid(walker, x[None], uf[None], dt)[:2]
            x, strikes = x[0], strikes + int(np.any(hit))
    assert strikes >= 4 and len(pieces) >= 3


def test_compiled_walker_rollouts_are_the_numpy_ones(small_tree, walker, monkeypatch):
    # closed loops without re-look-ups (the verifiers' and entry's test rollouts) from region
    # states entered at their nearest pieces: through strikes (expected and not), falls and
    # hand-overs, the compiled loop gives numpy's states, inputs, impacts and final clocks
    from lqrtree import kernels
    from lqrtree.policy import BatchPolicy
    from lqrtree.closedloop.simulation import simulate
    if not kernels.available():
        pytest.skip("numba off (not installed or LQRTREE_NUMBA=0)")
    tree, _ = small_tree
    rng = np.random.default_rng(5)
    X = walker.sample_states(walker.sample_region, rng, 240)
    X = X[walker.admissible(X)]
    # and states just before the gait's strike placed on pieces that end without one
    gait = tree.pieces[0].sol
    calm = np.nonzero([not p.impact for p in tree.pieces])[0]
    assert len(calm)
    Xs = gait.x0[-6:-1][rng.integers(0, 5, 40)] + rng.normal(0, 0.005, (40, 4))
    at = np.array([tree.flat().offsets[p] for p in calm[rng.integers(0, len(calm), 40)]])
    X = np.concatenate([X, Xs])
    entered = []

    def run(compiled):
        pol = BatchPolicy(tree, relookup=False, entry=False)
        assert pol.fast.walker is not None
        if not compiled:
            pol.fast.walker = None
            enter = pol._enter
            pol._enter = lambda which, t, x: (entered.append(int(which.sum())), enter(which, t, x))
        pol.reset(len(X))
        r = np.concatenate([pol.lookup(X[:-len(at)]), at])
        pol.piece, pol.offset = pol.fl.piece[r].copy(), pol.entry_clock(X, r)
        a = simulate(walker, pol, X, 0.4, walker.control_dt)
        b = simulate(walker, pol, a.x[:, -1], 1.6, walker.control_dt, t0=0.4)
        return a, b, pol

    fast, slow = run(True), run(False)
    # a loop that fell stays put with its input held and integrates no further, so the clock it
    # carries into a later call is its fall's: its inputs there are compared only while alive
    for a, b, alive in zip(fast[:2], slow[:2], (np.ones(len(X), bool), ~fast[0].fallen)):
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.u[alive], b.u[alive], rtol=0, atol=1e-9)
        dead = a.fallen & alive
        np.testing.assert_allclose(a.u[dead, -1], b.u[dead, -1], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(a.impacts, b.impacts)
        np.testing.assert_array_equal(a.fallen, b.fallen)
        for s, t in zip(a.impact_times, b.impact_times):
            np.testing.assert_allclose(s, t, rtol=0, atol=1e-12)
    live = ~fast[1].fallen
    np.testing.assert_array_equal(fast[2].piece[live], slow[2].piece[live])
    np.testing.assert_allclose(fast[2].offset[live], slow[2].offset[live], rtol=0, atol=1e-9)
    # the cases the loop has to get right all occur: strikes, falls, loops still walking, and
    # strikes on pieces that expect none (a look-up and entry in the middle of the rollout)
    total = fast[0].impacts + fast[1].impacts
    assert (total >= 2).sum() >= 10 and fast[1].fallen.sum() >= 10 and live.sum() >= 10
    assert sum(entered) >= 3


def test_compiled_cycle_sets_are_the_numpy_ones(small_tree, walker, monkeypatch):
    from lqrtree import kernels
    from lqrtree.goal import cycle as sets
    if not kernels.available():
        pytest.skip("numba off (not installed or LQRTREE_NUMBA=0)")
    tree, _ = small_tree
    gait = tree.pieces[0].sol
    rng = np.random.default_rng(6)
    X = np.concatenate([gait.x0[rng.integers(0, len(gait.t), 300)] + rng.normal(0, 0.01, (300, 4)),
                        walker.sample_states(walker.sample_region, rng, 100)])
    fast = [tree.goal.holds(walker, X, of) for of in ("core", "basin")]
    monkeypatch.setattr(sets, "scan_kernel", lambda sys: None)
    slow = [tree.goal.holds(walker, X, of) for of in ("core", "basin")]
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)
        assert 0 < a.sum() < len(X)
