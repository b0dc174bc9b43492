"""The sos verifier: agreement with Drake's RegionOfAttraction, soundness in simulation,
sanity against the sampling verifier, and failures that reject a branch instead of crashing."""
import copy

import numpy as np
import pytest

from lqrtree.funnels import sos
from lqrtree.funnels.sos.sdp import Sdp
from lqrtree.control import lqr, tvlqr
from lqrtree.funnels.geometry import ellipsoid_samples
from lqrtree.closedloop.simulation import simulate
from lqrtree.systems import Pendulum
from lqrtree.trajectory import Segment, Trajectory
from lqrtree.trajopt import collocate
from lqrtree.funnels.options import VerifierOptions
from lqrtree.funnels.falsification import end_set_hits
from lqrtree.funnels.sampling import sampling_rho


# ------------------------------------------------------------------------------------------
# the goal's region of attraction
# ------------------------------------------------------------------------------------------
def _drake_roa_rho(p, S, K, degree=3):
    """rho of pydrake's RegionOfAttraction for V = xbar'S xbar on the same Taylor polynomial of
    the (unsaturated) closed loop."""
    import pydrake.symbolic as sym
    from pydrake.systems.analysis import RegionOfAttraction, RegionOfAttractionOptions
    from pydrake.systems.primitives import SymbolicVectorSystem

    x = sym.MakeVectorContinuousVariable(2, "x")
    xb = np.array([x[0] - float(p.x_goal[0]), x[1] - float(p.x_goal[1])])
    u = np.array([float(p.u_goal[0]) - float(K[0, 0]) * xb[0] - float(K[0, 1]) * xb[1]])
    fcl = p.f_symbolic(x, u)
    at = {x[0]: float(p.x_goal[0]), x[1]: float(p.x_goal[1])}
    ft = np.array([sym.TaylorExpand(e, at, degree) for e in fcl])
    plant = SymbolicVectorSystem(state=x, dynamics=ft)
    ctx = plant.CreateDefaultContext()
    ctx.SetContinuousState(p.x_goal)
    opts = RegionOfAttractionOptions()
    V = sum(float(S[i, j]) * xb[i] * xb[j] for i in range(2) for j in range(2))
    opts.lyapunov_candidate = V
    opts.state_variables = x
    W = RegionOfAttraction(plant, ctx, opts)            # = V / rho
    pt = {x[0]: p.x_goal[0] + 0.1, x[1]: 0.2}
    return V.Evaluate(pt) / W.Evaluate(pt)


def test_taylor_model_is_pydrakes_taylor_expansion():
    import pydrake.symbolic as sym
    p = Pendulum()
    K, _ = lqr(p, p.x_goal, p.u_goal)
    x0, u0 = np.array([2.0, -1.0]), np.array([0.5])
    z = sym.MakeVectorContinuousVariable(2, "z")
    at = {z[0]: 0.0, z[1]: 0.0}
    zz = np.array([0.3, -0.4])
    x = [float(x0[0]) + z[0], float(x0[1]) + z[1]]
    u_lin = [float(u0[0]) - float(K[0, 0]) * z[0] - float(K[0, 1]) * z[1]]
    for mode, u in (((0,), u_lin), ((1,), [sym.Expression(float(p.u_max[0]))])):
        F = sos.taylor_closed_loop(p, x0, u0, K, mode, 3)
        ours = F[0] + F[1] @ zz + np.einsum("iab,a,b->i", F[2], zz, zz) \
            + np.einsum("iabc,a,b,c->i", F[3], zz, zz, zz)
        ref = [sym.TaylorExpand(e, at, 3).Evaluate({z[0]: zz[0], z[1]: zz[1]})
               for e in p.f_symbolic(x, u)]
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)


def test_taylor_model_without_f_symbolic_uses_the_jacobians():
    class NoSymbolic(Pendulum):
        f_symbolic = None

    p, q = Pendulum(), NoSymbolic()
    K, _ = lqr(p, p.x_goal, p.u_goal)
    for mode in ((0,), (1,), (-1,)):
        a = sos.taylor_closed_loop(p, [1.0, 2.0], [0.3], K, mode, 3)
        b = sos.taylor_closed_loop(q, [1.0, 2.0], [0.3], K, mode, 3)
        for Fa, Fb in zip(a, b):
            np.testing.assert_allclose(Fa, Fb, atol=1e-4)


def test_goal_rho_agrees_with_drake_region_of_attraction():
    p = Pendulum(torque_limit=1e3)                  # no saturation in the comparison
    K, S = lqr(p, p.x_goal, p.u_goal)
    ours = sos.sos_goal_rho(p, p.x_goal, p.u_goal, S, K, VerifierOptions())
    drake = _drake_roa_rho(p, S, K)
    assert ours > 1.0
    # the same Taylor model and the same V: the two bisections agree to the solvers' precision
    assert abs(ours - drake) <= 1e-6 * drake


def _converged(p, x0, u0, S, K, rho, rng, n=300):
    X = x0 + ellipsoid_samples(S, rho, n, rng)
    pol = lambda t, X: p.saturate(u0 - p.wrap(X - x0) @ K.T)
    roll = simulate(p, pol, X, 6.0, 0.005)
    d = p.wrap(roll.x[:, -1] - x0)
    return np.linalg.norm(d, axis=1) < 1e-2


@pytest.mark.parametrize("limit", [3.0, 1.0])
def test_goal_region_with_saturation_converges(limit, rng):
    p = Pendulum(torque_limit=limit)
    K, S = lqr(p, p.x_goal, p.u_goal)
    rho = sos.sos_goal_rho(p, p.x_goal, p.u_goal, S, K, VerifierOptions())
    assert rho > 0.5
    assert _converged(p, p.x_goal, p.u_goal, S, K, rho, rng).all()
    if limit == 1.0:
        # the saturated regions are certified too: larger than the unsaturated slab alone
        slab = sos.sos_goal_rho(p, p.x_goal, p.u_goal, S, K, VerifierOptions(sos={"saturation": "slab"}))
        assert rho > 2.0 * slab


# ------------------------------------------------------------------------------------------
# branches
# ------------------------------------------------------------------------------------------
#: knots (theta, thetadot, u) of a collocation from [2, -3] to the goal (duration below), used
#: only when collocation itself is unavailable, so that these tests do not hang on the planner's
_KNOTS_T = 2.7326026472105798
_KNOTS = np.array([
    [2.0, -3.0, -0.44186499208123264], [1.4098733566253836, -5.667619691513185, -0.6488943000672204],
    [0.4710222489403086, -7.839827512829496, -0.8962957048168849],
    [-0.621903911833059, -7.697169504638567, -0.9008450277263038],
    [-1.5327457783205387, -5.448564305253566, -0.6644188255061731],
    [-2.1031940410703447, -2.9590987247323137, -0.37038394811052944],
    [-2.3635265351685883, -0.9178924940031665, -0.1100825405255043],
    [-2.363032547868088, 0.9311613064379677, 0.13938364162525824],
    [-2.096257437663948, 3.0542992738676262, 0.43555101434027893],
    [-1.5023135794978915, 5.7086326435708, 0.8054972211687944],
    [-0.5451992465694002, 8.095636048975512, 1.1321381834490496],
    [0.600813368347757, 8.197597212020355, 1.1653761791571002],
    [1.5876921094718255, 6.049005128030705, 0.892970910296168],
    [2.249826361117669, 3.7336428735184812, 0.5653437012879466],
    [2.6432162243761304, 2.1515338803853847, 0.3258586235503408],
    [2.8674052543180952, 1.217576130598303, 0.17569236308092887],
    [2.994357171591812, 0.6923472377092464, 0.08107504082319116],
    [3.0670914369590507, 0.4009900368354282, 0.011968119814573925],
    [3.1095119751154137, 0.23417747084555468, -0.056435229944292724],
    [3.133328274933657, 0.1175734186415029, -0.15056389164254738],
    [np.pi, 0.0, -0.24019610027927935]])


@pytest.fixture(scope="module")
def branch():
    """The pendulum branch of tests/test_funnels.py: collocation from [2, -3] to the goal,
    TVLQR with the goal's S as final cost."""
    p = Pendulum()
    K, S = lqr(p, p.x_goal, p.u_goal)
    res = collocate(p, np.array([2.0, -3.0]), p.x_goal)
    if res.success:
        traj = res.trajectory
    else:
        x, u = _KNOTS[:, :2], _KNOTS[:, 2:]
        traj = Trajectory([Segment(np.linspace(0, _KNOTS_T, len(x)), x, u, p.f(x, u))])
    return p, tvlqr(p, traj, S)[0]


def _end_in_set(p, sol, rho, rho_f, rng, n=400):
    return end_set_hits(p, sol, rho, rho_f, n, rng)


@pytest.mark.parametrize("interpolation", ["exponential", "linear"])
def test_branch_funnel_is_sound(branch, rng, interpolation):
    p, sol = branch
    rho_f = 1.0
    rho = sos.sos_rho(p, sol, rho_f, VerifierOptions(sos={"interpolation": interpolation}), rng)
    assert rho.shape == sol.t.shape
    assert rho[-1] == rho_f and np.all(rho > 0)
    assert _end_in_set(p, sol, rho, rho_f, rng).all()


def test_branch_funnel_not_larger_than_sampling(branch, rng):
    p, sol = branch
    rho = sos.sos_rho(p, sol, 1.0, VerifierOptions(), rng)
    samp = sampling_rho(p, sol, 1.0, VerifierOptions(), rng)
    assert np.all(rho <= 1.1 * samp + 1e-9)
    assert rho[0] > 0.1 * samp[0]            # ... and not uselessly small


def test_branch_without_feedback_is_rejected(branch, rng):
    # without its gains the nominal cannot be held into a small end set: the program finds V̇
    # above ρ̇ on the boundary for every level and rejects the branch, where the same nominal
    # with its TVLQR earns a funnel
    p, sol = branch
    good = sos.sos_rho(p, sol, 1e-3, VerifierOptions(), rng)
    assert good[0] > 1e-3
    bad = copy.deepcopy(sol)
    bad.K[:] = 0.0
    with pytest.raises(sos.SosFailure, match="Vdot > rhodot"):
        sos.sos_rho(p, bad, 1e-3, VerifierOptions(), rng)


def test_failed_programs_reject_the_branch_with_a_reason(branch, rng, monkeypatch):
    p, sol = branch
    monkeypatch.setattr(Sdp, "solve", lambda self, chain, blk: (None, "forced failure"))
    with pytest.raises(sos.SosFailure, match="forced failure"):
        sos.sos_rho(p, sol, 1.0, VerifierOptions(), rng)
    with pytest.raises(sos.SosFailure):
        sos.sos_goal_rho(p, p.x_goal, p.u_goal, *lqr(p, p.x_goal, p.u_goal)[::-1], VerifierOptions())


def test_planner_counts_a_failed_sos_branch(monkeypatch):
    from lqrtree.planner import BuildOptions, Snapshot, build, extend, goal_tree
    p = Pendulum()
    opts = BuildOptions(verifier="sos", max_iter=4, seed=0)
    tree = goal_tree(p, opts, np.random.default_rng(0))
    fl = tree.flat()
    calls = []

    def boom(*a, **k):
        calls.append(1)
        raise sos.SosFailure("no level certified (test)")

    monkeypatch.setattr(sos.funnel, "sos_rho", boom)
    # a sample the collocation connects (seeded): the branch reaches the verifier, which rejects it
    ext = extend(p, Snapshot(fl.x0, fl.form, fl.rho, np.arange(len(fl.rho))), np.array([2.6, 0.5]), 0, opts)
    assert not ext.success and calls
    assert ext.reason == "verification failed (SosFailure: no level certified (test))"
    # a build counts every such branch as a failed sample, by reason, and grows nothing
    calls.clear()
    out, rep = build(p, opts, goal=tree.goal)
    assert out.n_nodes == 1 and len(calls) >= 1
    assert rep.failure_reasons.get("verification failed") == len(calls)
    assert rep.samples_failed == sum(rep.failure_reasons.values()) >= len(calls)
