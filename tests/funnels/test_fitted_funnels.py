"""A walker's branch funnels fitted to its rollouts (lqrtree.funnels.fitted): certified forms that
hold more than the TVLQR's S, states inside them that walk, their early verdicts the full test's,
and tree files that keep them."""
import numpy as np
import pytest

from lqrtree import planner
from lqrtree.evaluation import region_states, rollouts, success
from lqrtree.funnels.certificate import Branch
from lqrtree.funnels.fitted import FittedOptions, fitted_basin, fitted_funnel, passes
from lqrtree.funnels.geometry import ellipsoid_samples, region_scale
from lqrtree.funnels.fitted import succeeds
from lqrtree.goal.cycle import CycleGoal
from lqrtree.planner import build_options
from lqrtree.systems import get_system
from lqrtree.tree import Tree, load

from drake_walker import walks_in_drake


@pytest.fixture(scope="module")
def walker():
    return get_system("compass-gait")


@pytest.fixture(scope="module")
def branch(walker, walker_goal):
    """One branch onto the gait (a sample pushed off it), its funnel fitted to its rollouts."""
    tree = Tree(walker, goal=walker_goal)
    snap = planner.snapshot(tree, with_tree=True)
    opts = build_options(walker, funnels="fitted", leads_s=(0.3, 0.6, 0.9))
    x_s = walker_goal.funnel.x0[20] + np.array([0.03, 0.0, 0.4, 0.2])
    ext = planner.extend(walker, snap, x_s, [0, 1], opts)
    assert ext.success, ext.reason
    t = tree.copy()
    t.commit = True                               # as a build with these funnels marks its tree
    t.add_node(ext.sols, ext.rhos, ext.parent_row, impacts=[True] * (len(ext.sols) - 1), forms=ext.forms)
    return tree, t, x_s, ext


def _branch_rows(t):
    fl = t.flat()
    return fl, np.nonzero((np.array([t.pieces[p].node for p in fl.piece]) == 1) & (fl.rho > 0))[0]


def test_a_fitted_funnel_is_certified_blockwise_and_holds_its_sample(walker, branch):
    _, t, x_s, ext = branch
    assert ext.forms is not None and len(ext.forms) == len(ext.sols)
    for F, rho, sol in zip(ext.forms, ext.rhos, ext.sols):
        assert F.shape == sol.S.shape
        assert np.all(np.linalg.eigvalsh(F)[:, 0] > 0)
        assert set(np.unique(rho)) <= {0.0, 1.0}
        # the forms are the fit's, not the TVLQR's, which the branch keeps for its gains
        assert not np.allclose(F, sol.S)
    assert ext.rhos[0][0] == 1.0
    fl = t.flat()
    np.testing.assert_array_equal(fl.cost[-len(ext.sols[-1].t):], ext.sols[-1].S)
    assert t.contains(x_s)


def _inside_branch(walker, t, k: int, seed: int) -> np.ndarray:
    """k fresh states (not the certificate's) uniformly in random rows' slices of branch 1."""
    fl, rows = _branch_rows(t)
    rng = np.random.default_rng(seed)
    X = []
    while len(X) < k:
        r = rows[rng.integers(len(rows))]
        x = fl.x0[r] + ellipsoid_samples(fl.form[r], fl.rho[r], 1, rng)[0]
        if walker.admissible(x) and t.contains(x):
            X.append(x)
    return np.array(X)


def test_states_inside_a_fitted_funnel_walk_into_the_gait(walker, branch):
    _, t, _, _ = branch
    ok = success(t, rollouts(t, _inside_branch(walker, t, 150, 11)))
    print("inside a fitted funnel: success", ok.mean())
    # (before the certificate's rollouts entered in the fitted form and its draw filled the
    # ellipsoid's volume, 5-10 % of such states failed: docs/walker.md)
    assert ok.mean() >= 0.98


@pytest.mark.slow
def test_states_inside_a_fitted_funnel_walk_in_drakes_simulator(walker, branch):
    """Issue 22: states inside the fitted funnel, in Drake's own CompassGait and Simulator under
    the tree's controller, keep walking (at least 0.99 of them: here all)."""
    _, t, _, _ = branch
    X = _inside_branch(walker, t, 30, 21)
    ok = np.array([walks_in_drake(walker, t, x) for x in X])
    assert ok.mean() >= 0.99, f"{(~ok).sum()} of {len(X)} fell or stopped in Drake's simulator"


def test_early_verdicts_by_the_goals_basin_are_the_full_tests(walker, branch):
    tree, _, _, ext = branch
    sub, t_row = tree.down_from(ext.parent_row)
    first = len(sub.flat().t)
    sub.add_node(ext.sols, [np.ones(len(s.t)) for s in ext.sols], t_row, impacts=[True] * (len(ext.sols) - 1))
    fl = sub.flat()
    rng = np.random.default_rng(5)
    rows = rng.integers(first, len(fl.t), size=120)
    d = rng.standard_normal((120, walker.n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X = fl.x0[rows] + region_scale(walker) * d * rng.uniform(0.02, 0.5, 120)[:, None]
    full = succeeds(sub, X, rows, refine=True)
    assert 0.1 < full.mean() < 0.95              # both verdicts are exercised
    np.testing.assert_array_equal(passes(sub, X, rows), full)


def _slice(sol, lo, hi):
    from dataclasses import replace
    return replace(sol, **{k: getattr(sol, k)[lo:hi] for k in ("t", "x0", "u0", "xd0", "S", "Sdot", "K")})


def test_verdicts_at_the_hand_over_to_a_certified_parent_are_the_full_tests(walker, branch):
    """The branch split in two along its last piece: node 1 (the last piece's second half, its
    certified fitted funnel) and node 2 (the rest, ending on node 1's first row, the same
    nominal state): node 2's test loops judged where they stand at the hand-over to node 1
    agree with the success test, and that early verdict is reached."""
    tree, _, _, ext = branch
    sols, forms, rhos = list(ext.sols), list(ext.forms), list(ext.rhos)
    k = len(sols[-1].t) // 2
    assert rhos[-1][k:].min() > 0                 # node 1 is certified all along
    t = tree.copy()
    t.commit = True
    fl0 = t.flat()
    t.add_node([_slice(sols[-1], k, None)], [rhos[-1][k:]], ext.parent_row, forms=[forms[-1][k:]])
    node1_row = len(fl0.t)
    sub, t_row = t.down_from(node1_row)
    first = len(sub.pieces)
    head = sols[:-1] + [_slice(sols[-1], 0, k + 1)]
    sub.add_node(head, [np.ones(len(s.t)) for s in head], t_row, impacts=[True] * (len(head) - 1),
                 forms=forms[:-1] + [forms[-1][:k + 1]])
    fl = sub.flat()
    rng = np.random.default_rng(7)
    lo = int(fl.offsets[first])
    rows = rng.integers(lo, len(fl.t), size=120)
    Y = np.concatenate([ellipsoid_samples(fl.form[r], 1.0, 1, rng) for r in rows])
    X = fl.x0[rows] + Y * rng.uniform(0.5, 6.0, 120)[:, None]
    full = succeeds(sub, X, rows, refine=True)
    import lqrtree.funnels.fitted as fitted
    seen = {}
    real = fitted._in_parent_at_hand_over

    def spy(*args):
        out = real(*args)
        seen["early"] = int(out.sum())
        return out

    fitted._in_parent_at_hand_over = spy
    try:
        early = passes(sub, X, rows, branch_from=first)
    finally:
        fitted._in_parent_at_hand_over = real
    print(f"success {full.mean():.2f}; judged at the hand-over {seen.get('early')}")
    assert 0.1 < full.mean() < 0.95
    assert seen.get("early", 0) >= 10             # the hand-over's verdict is reached
    assert not (full & ~early).any()              # a loop that succeeds is never judged a failure
    assert (early & ~full).sum() <= 2             # the parent's (sampled) certificate: at most 2 of 120


def test_the_certificates_draw_reaches_the_ends_of_a_long_ellipsoid():
    from lqrtree.funnels.fitted import in_ellipsoid
    Q = np.diag([1 / 0.01 ** 2, 1.0, 1 / 0.01 ** 2, 1 / 0.01 ** 2])   # one axis 100 times the others
    Y = in_ellipsoid(Q, np.random.default_rng(0), 2000, 2000)
    np.testing.assert_allclose(np.einsum("bi,ij,bj->b", Y[:2000], Q, Y[:2000]), 1.0, rtol=1e-9)
    assert np.all(np.einsum("bi,ij,bj->b", Y[2000:], Q, Y[2000:]) <= 1.0 + 1e-9)
    # as the ball's image: |y_1| > 0.8 on about 9 % of its boundary and 2.5 % of its volume
    # (directions uniform in y put none of 2000 there: levelset.sample_set)
    assert np.mean(np.abs(Y[:2000, 1]) > 0.8) > 0.05
    assert np.mean(np.abs(Y[2000:, 1]) > 0.8) > 0.01


def test_fitted_forms_survive_the_tree_file(walker, branch, tmp_path):
    tree, t, _, _ = branch
    tree.save(str(tmp_path / "plain.npz"))
    with np.load(tmp_path / "plain.npz") as z:
        assert "form" not in z.files              # a tree without fitted forms: the file as before
    t.save(str(tmp_path / "tree.npz"))
    back = load(str(tmp_path / "tree.npz"))
    a, b = t.flat(), back.flat()
    np.testing.assert_array_equal(a.form, b.form)
    np.testing.assert_array_equal(a.cost, b.cost)
    np.testing.assert_array_equal(a.rho, b.rho)
    assert back.commit
    assert [p.form is None for p in back.pieces] == [p.form is None for p in t.pieces]


def test_a_block_whose_states_all_fail_has_no_funnel(walker, branch, monkeypatch):
    tree, _, _, ext = branch
    import lqrtree.funnels.fitted as fitted
    calls = []

    def nominal_only(sub, X, rows, **_):          # only the nominal walks
        calls.append(len(X))
        return np.arange(len(X)) == 0 if len(calls) == 1 else np.zeros(len(X), bool)

    monkeypatch.setattr(fitted, "passes", nominal_only)
    cert = fitted_funnel(Branch(walker, ext.sols, 1.0, np.random.default_rng(0), tree=tree, target=ext.parent_row,
                                fitted=FittedOptions(train=8, confirm=6, rounds=1, shrinks=1)))
    assert cert.certifier == "fitted" and all(not r.any() for r in cert.rhos)
    assert cert.stats.blocks > 0 and cert.stats.certified == 0          # the nominal passed


def test_fitted_funnels_need_the_simulation_verifier(walker):
    with pytest.raises(ValueError, match="simulation verifier"):
        build_options(walker, verifier="sampling", funnels="fitted")
    with pytest.raises(ValueError, match="unknown funnels"):
        build_options(walker, funnels="round")


@pytest.fixture(scope="module")
def fitted_goal(walker, walker_goal):
    """The gait's basin fitted to its controller's rollouts (8 blocks here, 32 by default: the
    test's minute)."""
    cert = fitted_basin(walker, walker_goal, np.random.default_rng(0), FittedOptions(goal_blocks=8))
    assert cert.stats.blocks == 8 and cert.stats.certified >= 6, cert.stats
    return CycleGoal(walker_goal.funnel, cert.rhos[0], walker_goal.core, walker_goal.info, form=cert.forms[0])


def test_a_fitted_basin_holds_far_more_of_the_region_than_the_basin(walker, walker_goal, fitted_goal):
    X = region_states(walker, 1000, 4)
    adm = walker.admissible(X)
    old = (walker_goal.holds(walker, X, "basin") & adm).mean()
    new = (fitted_goal.holds(walker, X, "basin") & adm).mean()
    print(f"region states in the basin: {old:.3f}, in the fitted basin {new:.3f}")
    assert new >= 0.01 and new >= 5 * old


def test_states_inside_the_fitted_basin_walk_under_the_gaits_controller(walker, fitted_goal):
    """Fresh states (not the certificate's) uniformly inside the fitted basin's slices."""
    tree = Tree(walker, goal=fitted_goal)
    fl, rng, X = tree.flat(), np.random.default_rng(5), []
    while len(X) < 150:
        r = int(rng.integers(len(fl.t)))
        x = fl.x0[r] + ellipsoid_samples(fl.form[r], fl.rho[r], 1, rng)[0]
        if walker.admissible(x):
            X.append(x)
    X = np.array(X)
    assert fitted_goal.holds(walker, X, "basin").mean() >= 0.95     # the goal's own test agrees
    ok = success(tree, rollouts(tree, X, root_only=True))
    print("inside the fitted basin: success", ok.mean())
    assert ok.mean() >= 0.98


def test_a_fitted_basin_survives_the_tree_file(walker, fitted_goal, tmp_path):
    Tree(walker, goal=fitted_goal).save(str(tmp_path / "tree.npz"))
    back = load(str(tmp_path / "tree.npz")).goal
    np.testing.assert_array_equal(back.form, fitted_goal.form)
    np.testing.assert_array_equal(back.funnel.S, fitted_goal.funnel.S)     # the branches' final cost
    X = region_states(walker, 200, 6)
    np.testing.assert_array_equal(back.holds(walker, X, "basin"), fitted_goal.holds(walker, X, "basin"))
