"""Entry by simulation's verdicts at the first certified funnel (issue 33, item 1) on a small
walker tree of the default kind (fitted branch funnels certified by rollouts to the goal, so a
loop that enters one stays on its chain): a candidate accepted because its model rollout stood in
a funnel of the tree walks under the policy, which enters that funnel at the same check and
follows it."""
import numpy as np
import pytest

from lqrtree.closedloop.simulation import simulate, step_hybrid
from lqrtree.evaluation import rollouts, success
from lqrtree.planner import build, build_options
from lqrtree.policy import BatchPolicy
from lqrtree.policy.entry import choose
from lqrtree.systems import get_system


@pytest.fixture(scope="module")
def walker_tree(walker_goal):
    w = get_system("compass-gait")
    tree, _ = build(w, build_options(w, max_iter=12, max_samples=30, seed=1), goal=walker_goal)
    assert tree.commit and not tree.by_cost
    X = w.sample_states(w.eval_region, np.random.default_rng(11), 160)
    return tree, X[[not tree.contains(x) for x in X]][:60]


def _chain(tree, row: int) -> set:
    """The pieces a loop entered at flat ``row`` follows without a look-up: down to the goal's."""
    p, out = int(tree.flat().piece[row]), set()
    while p not in out:
        out.add(p)
        p = tree.pieces[p].next_piece
    return out | {i for i, q in enumerate(tree.pieces) if q.node == 0}


def test_a_candidate_accepted_at_its_first_certified_funnel_walks(walker_tree):
    tree, X = walker_tree
    pol = BatchPolicy(tree)
    pol.reset(len(X))
    _, found = pol.chooser.choose(pol, X, 0.0)
    assert pol.chooser.recheck_s == pol.chooser.options.check_s
    # the oracle: verdicts in the goal's funnel only (the rule before); each of its states is found
    _, found_goal = choose(pol, X, 0.0, pol.chooser.options)
    assert found.sum() >= 3 and np.all(found | ~found_goal)
    # the closed loops under the policy, over the evaluation's horizon: the loops chosen for leave
    # their chain only at the entry's checks, into a funnel the tree claims, and then follow it
    pol.reset(len(X))
    events, pieces, recheck = [], [], pol._recheck

    def spy(t, Xt):
        was = pol.chosen.copy()
        recheck(t, Xt)
        events.extend((i, t[i], Xt[i].copy()) for i in np.nonzero(was & ~pol.chosen)[0])

    def loop(t, Xt):
        u = pol(t, Xt)
        pieces.append(pol.piece.copy())
        return u

    pol._recheck = spy
    roll = simulate(tree.system, loop, X, tree.horizon(), tree.system.control_dt)
    entered = np.zeros(len(X), dtype=bool)
    for i, t, x in events:
        m = t / pol.chooser.recheck_s
        assert abs(m - round(m)) < 1e-6 and round(m) >= 1 and found[i], (i, t)   # at a check
        assert tree.contains(x)
        k, row = int(round(t / tree.system.control_dt)), pol.lookup(x[None])[0]
        assert pieces[k][i] == tree.flat().piece[row]
        if tree.commit:                          # committed to the branch it entered
            assert all(p[i] in _chain(tree, row) for p in pieces[k:]), i
        entered[i] = True
    assert entered.sum() >= 2
    # and they walk: the evaluation's success test on these closed loops
    ok = success(tree, roll)
    assert ok[entered].all() and ok[found].mean() >= 0.9
    assert ok.sum() >= success(tree, rollouts(tree, X, entry=False)).sum()


def test_the_single_state_controller_enters_the_same_funnel(walker_tree):
    # through the recheck: the compiled controller and the batch policy give the same inputs
    tree, X = walker_tree
    pol = BatchPolicy(tree)
    pol.reset(len(X))
    _, found = pol.chooser.choose(pol, X, 0.0)
    dt = tree.system.control_dt
    switched = 0
    for x in X[found][:4]:
        ctrl, one = tree.controller(), BatchPolicy(tree)
        ctrl.reset()
        one.reset(1)
        for k in range(700):
            u1, u2 = ctrl(k * dt, x), one(k * dt, x[None])[0]
            assert np.allclose(u1, u2, atol=1e-9) and ctrl.piece == one.piece[0], k
            assert ctrl._chosen == one.chosen[0] and ctrl._committed == one.committed[0], k
            x = step_hybrid(tree.system, x[None], u1[None], dt)[0][0]
        switched += not one.chosen[0]
    assert switched >= 1
