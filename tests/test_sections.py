"""The walker's goal certified on its post-impact section (lqrtree.goal.sections, issue 22): E_0's
certificate, its level sets, the funnel as E_0's exact preimage, and a tree on that goal."""
import numpy as np
import pytest

from lqrtree.closedloop.chain import Chain
from lqrtree.evaluation import rollouts, success
from lqrtree.funnels.levelset import LevelSet
from lqrtree.funnels.poincare import CertifyOptions, post_impact_set
from lqrtree.goal import SectionGoal
from lqrtree.systems import get_system
from lqrtree.tree import Tree, load

from drake_walker import walks_in_drake


@pytest.fixture(scope="module")
def walker():
    return get_system("compass-gait")


@pytest.fixture(scope="module")
def section_goal(walker, walker_goal):
    """The default gait's goal with a small E_0 (fewer training walkers and certificate draws
    than the build's: a test of the construction, not the build's certificate)."""
    E0 = post_impact_set(Chain(walker, walker_goal.pieces()), seed=0, train=300, synthetic=1500,
                         certify=CertifyOptions(n_boundary=300, n_interior=100))
    g = walker_goal
    info = dict(g.info, sections=E0.report)
    return SectionGoal(walker, g.funnel, g.rho, E0.level_set, E0.section.D, E0.section.W, 2, info), E0


def test_level_set_radius_is_the_first_crossing(rng):
    """r*(d) solves V(r d) = 1 with V below 1 before it (degree 4), and is 1/sqrt(d'Qd) for an
    ellipsoid."""
    q = 9
    A = rng.standard_normal((q, q))
    Q = A @ A.T / q
    Q[:3, :3] += np.eye(3)
    ls = LevelSet(Q, 4)
    d = rng.standard_normal((300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = ls.radius(d)
    assert np.all(np.isfinite(r)) and np.allclose(ls.V(r[:, None] * d), 1.0, atol=1e-9)
    inner = (np.linspace(0.01, 0.99, 50)[None, :, None] * r[:, None, None] * d[:, None, :]).reshape(-1, 3)
    assert np.all(ls.V(inner) < 1.0)
    assert ls.contains(0.5 * r[:, None] * d).all() and not ls.contains(1.01 * r[:, None] * d).any()
    assert np.allclose(LevelSet(np.diag([4.0, 1.0, 0.25]), 2).radius(np.eye(3)), [0.5, 1.0, 2.0])


def test_the_post_impact_set_maps_into_itself_on_fresh_states(walker, section_goal, rng):
    """Certified, and an independent draw (more states than the certificate's) agrees: every
    post-impact state of E_0 strikes once, gait-like, into lam E_0."""
    goal, E0 = section_goal
    assert E0.report["failed"] == 0 and E0.report["lam"] == 0.97 and E0.report["max_image_level"] < 0.97
    from lqrtree.funnels.levelset import sample_set
    cs = E0.section
    X = cs.lift(sample_set(E0.level_set, rng, 400, 200))
    X = X[walker.admissible(X) & ~walker.guard_active(X)]
    pre, ok, _ = cs.walk(X, 0.0)
    assert ok.mean() >= 0.99
    post = walker.reset(pre[ok])
    assert E0.contains(post, 0.97).mean() >= 0.99
    # and E_0 is no point: it holds the gait's post-impact state and more than a sliver around it
    assert E0.contains(cs.origin[None])[0] and np.linalg.eigvalsh(E0.level_set.Q).min() < 100


def test_states_in_the_preimage_walk_into_the_gait_and_the_tree_keeps_the_goal(walker, section_goal, tmp_path):
    """The goal's funnel (E_0's preimage within two strikes) holds more of the region than the
    time-indexed goal's rows, and its states pass SPEC's success test under the tree's policy;
    the tree file keeps the goal; the policy sends claimed states to the goal."""
    goal, E0 = section_goal
    tree = Tree(walker, goal=goal)
    X = walker.sample_states(walker.eval_region, np.random.default_rng([3, 3]), 400)
    claimed = goal.claims(walker, X)
    rows_hold = np.array([len(tree.containing(x)) > 0 for x in X])
    assert claimed.sum() >= 3 and claimed.sum() > rows_hold.sum()
    assert all(tree.contains(x) for x in X[claimed])
    ok = success(tree, rollouts(tree, X[claimed]))
    assert ok.all()
    tree.save(tmp_path / "tree.npz")
    back = load(tmp_path)
    assert isinstance(back.goal, SectionGoal)
    np.testing.assert_array_equal(back.goal.certified.level_set.Q, E0.level_set.Q)
    np.testing.assert_array_equal(back.goal.claims(walker, X), claimed)
    ctrl = back.controller()
    ctrl.reset()
    u = ctrl(0.0, X[claimed][0])
    assert u.shape == (1,) and np.isfinite(u).all() and ctrl.piece == 0


@pytest.mark.slow
def test_states_in_the_goals_funnel_walk_in_drakes_simulator(walker, section_goal):
    """Issue 22: states inside the section goal's funnel (E_0's preimage), run in Drake's own
    CompassGait and Simulator under the tree's controller, keep walking (at least 0.99 of them)."""
    goal, _ = section_goal
    tree = Tree(walker, goal=goal)
    X = walker.sample_states(walker.eval_region, np.random.default_rng([4, 4]), 1500)
    X = X[goal.claims(walker, X)][:40]
    assert len(X) >= 20
    ok = np.array([walks_in_drake(walker, tree, x) for x in X])
    assert ok.mean() >= 0.99, f"{(~ok).sum()} of {len(X)} fell or stopped in Drake's simulator"
