"""A walker's branch funnel shaped by its data (issue 22, item 2): on each block of a branch's rows
(``blocks`` per piece), the ellipsoid {xbar' F xbar <= 1}, F = D^-1 Q D^-1 in the region's units
D, that an SDP (:func:`lqrtree.funnels.levelset.fit_level`) fits to labelled rollouts: it holds
as many of the training states whose closed loop walks as it can and none whose loop fails; then
it is tested on fresh states drawn after it is fixed (a third inside, the rest on its boundary,
at random rows of the block; ``confirm`` of them) and, once they all pass, certified on
``certify`` more, each run as the policy runs a state it enters there (the
clock refined along the flow, the branch's chain followed without re-look-up down to the gait,
the saturated input held at the control rate) and judged by the evaluation's success test, which
ends in the goal's certified set.  A failing state joins the excluded ones and the block is
fitted again (``rounds`` times); a block that still fails is shrunk and tried again (``shrinks``
times), and has no funnel if that fails too.

Why: the TVLQR's S makes slices thin in the walker's energy, along which its closed loop in fact
recovers states far out (docs/walker.md); the SDP's shape follows what the loop recovers.  The
claim is sampled: with ``certify`` fresh states all passing, the share of the block's draw that
fails is below ln(1/beta)/certify with confidence 1 - beta for one test of a fixed set (Cunis,
arXiv 2306.02832), ln(T/beta)/certify over the T tests a block may take; the draw is the one
``lqrtree evaluate --inside`` makes, which measures the rate on the whole tree.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..closedloop.chain import Chain, Piece
from ..closedloop.simulation import simulate
from ..closedloop.tracking import Tracker
from .certificate import Branch, Certificate, Stats
from .geometry import boundary_points, ellipsoid_samples, region_scale
from .levelset import fit_level
from .options import FittedOptions

#: the periods past a row's time to go after which a loop in a set the goal promises is judged by it
BASIN_AFTER_PERIODS = 3.0
#: how long past the latest nominal hand-over a branch's test loops are looked at on the chain below
HANDOVER_SLACK_S = 0.05


def _blocks(fl, pieces: range, k: int) -> list[np.ndarray]:
    out = []
    for p in pieces:
        lo, hi = int(fl.offsets[p]), int(fl.offsets[p + 1])
        out += [b for b in np.array_split(np.arange(lo, hi), min(k, hi - lo)) if len(b)]
    return out


def _ball(rng, k: int, n: int, r_min: float, r_max: float) -> np.ndarray:
    """k directions at radii half log-uniform in [r_min, r_max], half uniform in the ball's volume
    (the boundary's neighbourhood is where a fit needs its excluded states)."""
    d = rng.standard_normal((k, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.where(np.arange(k) % 2 == 0, np.exp(rng.uniform(np.log(r_min), np.log(r_max), k)),
                 r_max * rng.uniform(size=k) ** (1 / n))
    return r[:, None] * d


def succeeds(sub, X: np.ndarray, rows: np.ndarray, refine: bool = False) -> np.ndarray:
    """The test behind every walker certificate by rollouts (Reist & Tedrake 2010's falsification
    with the paper's end condition): each state, started on its row of ``sub`` (``refine``: its
    clock refined along the flow, as the policy enters it there) and run under its tracking law
    without re-look-ups, passes the evaluation's success test (states below the ground pass: no
    funnel claims them)."""
    sys = sub.system
    roll = Tracker(sub).run(X, rows, sub.horizon(), refine=refine)
    return sub.goal.success(sys, roll) | ~sys.admissible(X)


def passes(sub, X: np.ndarray, rows: np.ndarray, branch_from: int | None = None) -> np.ndarray:
    """:func:`succeeds` for states X on their rows of ``sub`` (entered as
    the policy enters them), decided early where a certificate allows it:

    1. with ``branch_from`` (the first piece of the branch under test; the pieces before it are
       certified), a loop that stands, at its own hand-over to the branch's parent (its clock
       restarted at each strike, as the tracker's), inside the parent's certified slice at its
       clock (the goal's piece: a set the goal promises) passes by that certificate;
    2. a loop that, ``BASIN_AFTER_PERIODS`` periods after its row's time to go, stands in a set
       whose certificate promises the success test (:meth:`lqrtree.goal.CycleGoal.promises`: the
       clock goal's basin, the section goal's E_0 preimage) passes by it;
    3. the others are run on to the success test's horizon (a fall fails at once).

    Each stage continues the loops of the one before (one tracker), so an early verdict costs
    only the time it saves."""
    sys, goal = sub.system, sub.goal
    if not hasattr(goal, "promises") or not len(X):
        return succeeds(sub, X, rows, refine=True)
    fl = sub.flat()
    T1 = float(np.max(fl.tgo[rows])) + BASIN_AFTER_PERIODS * goal.period_s
    if T1 >= sub.horizon():
        return succeeds(sub, X, rows, refine=True)
    ok = np.zeros(len(X), bool)
    live = np.arange(len(X))
    tr = Tracker(sub)
    t = 0.0
    if branch_from is not None and branch_from < len(sub.pieces):
        last = sub.pieces[-1]
        h = int(fl.offsets[last.next_piece]) + last.next_index
        T_h = min(float(np.max(fl.tgo[rows]) - fl.tgo[h]) + HANDOVER_SLACK_S, T1)
        tau0 = tr.entry_clock(np.atleast_2d(X), rows)
        roll = tr.run(X, rows, T_h, refine=True)
        xe, t = roll.x[:, -1], T_h
        alive = ~roll.fallen & np.all(np.isfinite(xe), axis=1)
        early = alive & _in_parent_at_hand_over(sub, tr, roll, rows, tau0, branch_from, h)
        ok[early] = True
        go = alive & ~early
        tr.select(go)
        live, x_now = live[go], xe[go]
        if not len(live):
            return ok | ~sys.admissible(X)
        roll = simulate(sys, tr, x_now, T1 - t, sys.control_dt, t0=t)
    else:
        roll = tr.run(X, rows, T1, refine=True)
    xe = roll.x[:, -1]
    alive = ~roll.fallen & np.all(np.isfinite(xe), axis=1)
    good = np.zeros(len(live), bool)
    good[alive] = goal.promises(sys, xe[alive])
    ok[live[good]] = True
    rest = live[alive & ~good]
    if len(rest):
        ok[rest] = succeeds(sub, X[rest], rows[rest], refine=True)
    return ok | ~sys.admissible(X)


def _in_parent_at_hand_over(sub, tr, roll, rows, tau0, branch_from: int, h: int) -> np.ndarray:
    """Per loop of ``roll`` (started on ``rows`` of ``sub`` at clocks ``tau0``), whether at its
    hand-over to flat row ``h`` (the branch's parent) it lies in the parent's certified slice.
    The branch's pieces from the entry piece e to the last L strike L - e times; the clock
    restarts at each (resync), so the hand-over comes at the last expected strike plus L's
    length, or (e = L) at L's end less the entry clock.  A loop that struck otherwise, or hands
    over after the rollout's end, is not judged here."""
    fl, sys = sub.flat(), sub.system
    L = len(sub.pieces) - 1
    e = fl.piece[rows]
    need = L - e
    dt = float(roll.t[1] - roll.t[0])
    t_h = np.full(len(rows), np.inf)
    for i in range(len(rows)):
        times = roll.impact_times[i]
        if len(times) < need[i] or (need[i] == 0 and len(times)):
            continue
        t_h[i] = (tr.tf[L] - tau0[i]) if need[i] == 0 else times[need[i] - 1] + tr.tf[L] - tr.t0[L]
        later = [s_ for s_ in times[need[i]:] if s_ < t_h[i]]
        if later:
            t_h[i] = np.inf                       # a strike before the hand-over that no piece expects
    k = np.round(t_h / dt)
    ok = np.isfinite(t_h) & (k < len(roll.t))
    out = np.zeros(len(rows), bool)
    idx = np.nonzero(ok)[0]
    if not len(idx):
        return out
    X = roll.x[idx, k[idx].astype(int)]
    p = fl.piece[h]
    if sub.pieces[p].node == 0:
        out[idx] = sub.goal.promises(sys, X)
        return out
    tau = fl.t[h] + (k[idx] * dt - t_h[idx])
    pp = np.full(len(idx), p)
    i0, i1, a, x0 = tr.nominal(tau, pp)
    r = np.where(a < 0.5, i0, i1)
    d = sys.wrap(X - x0)
    v = np.einsum("bi,bij,bj->b", d, fl.form[r], d)
    out[idx] = (fl.rho[r] > 0) & (v <= fl.rho[r])
    return out


def in_ellipsoid(Q: np.ndarray, rng, n_boundary: int, n_interior: int) -> np.ndarray:
    """Points of {y' Q y <= 1} as the policy's test draws them (the unit ball's image under the
    ellipsoid's affine map: on its boundary, then uniform in its volume).  Directions uniform in
    y itself would leave the ends of its long axes, where the failures are, almost unsampled."""
    d = rng.standard_normal((n_boundary, len(Q)))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([boundary_points(Q, 1.0, d), ellipsoid_samples(Q, 1.0, n_interior, rng)])


def fit_blocks(sub, pieces: range, blocks: list[np.ndarray], base: list[np.ndarray],
               rng: np.random.Generator, opt: FittedOptions, judge=None, first_alone: bool = True):
    """The engine of the fitted funnels: on each block of flat rows of ``sub`` (inside its
    ``pieces``) an ellipsoid in region units, trained, fitted, tested and certified by ``judge``
    (module docstring).  ``base``: each piece's form where no block is certified.  Returns (forms
    per piece, certified per block, what the tests saw: :class:`~lqrtree.funnels.certificate.Stats`);
    with ``first_alone`` the first block is certified before the others, which are not tried when
    it fails.  ``judge(sub, X, rows)``: whether each
    state passes (default :func:`passes`)."""
    judge = judge or passes
    sys = sub.system
    fl = sub.flat()
    D = region_scale(sys)
    Dinv = 1.0 / D
    B, n = len(blocks), sys.n
    Q = [None] * B
    good, bad = [None] * B, [None] * B
    certified = np.zeros(B, bool)
    seen = {"states": 0, "failed": 0, "rounds": 0, "solver_failures": 0}

    def forms_of(only_certified: bool):
        """Per piece, each row's form: its block's fit in x's units (``base`` where none)."""
        out = []
        for p, F0 in zip(pieces, base):
            lo = int(fl.offsets[p])
            F = F0.copy()
            for b, rows in enumerate(blocks):
                sel = rows[(rows >= lo) & (rows < lo + len(F))] - lo
                if len(sel) and Q[b] is not None and (certified[b] or not only_certified):
                    F[sel] = Dinv[:, None] * Q[b] * Dinv[None, :]
            out.append(F)
        return out

    def install():
        """The forms on ``sub``'s pieces, so that its loops enter as the policy will (the
        clock's refinement along the flow is measured in the funnel's form)."""
        for p, F in zip(pieces, forms_of(False)):
            sub.pieces[p].form = F
        sub.changed()

    def run(rows_per_block, Y_per_block):
        rows = np.concatenate(rows_per_block)
        X = fl.x0[rows] + D * np.concatenate(Y_per_block)
        ok, adm = judge(sub, X, rows), sys.admissible(X)
        seen["states"] += len(X)
        cut = np.cumsum([len(y) for y in Y_per_block])[:-1]
        return np.split(ok, cut), np.split(adm, cut)

    def certify(which: list[int]):
        """Train, fit and test the blocks ``which`` together (one batch of rollouts per step)."""
        rows_t = [blocks[b][rng.integers(len(blocks[b]), size=opt.train)] for b in which]
        Y_t = [_ball(rng, opt.train, n, opt.r_min, opt.radius) for _ in which]
        ok_t, adm_t = run(rows_t, Y_t)
        for b, y, o, a in zip(which, Y_t, ok_t, adm_t):
            good[b], bad[b] = y[o & a], y[~o & a]
        done = np.ones(B, bool)         # certified, given up, or not in ``which``
        done[which] = False
        for rnd in range(opt.rounds + 1 + opt.shrinks):
            for b in np.nonzero(~done)[0]:
                refit = rnd <= opt.rounds
                if refit:
                    try:
                        Q[b] = fit_level(good[b], np.ones(len(good[b])), bad[b], opt.radius, 2).Q
                    except RuntimeError:       # the solver's numerical failure: shrink what was fitted
                        seen["solver_failures"] += 1
                        refit = False
                if not refit:
                    if Q[b] is None:
                        done[b] = True         # nothing fitted at all: no funnel on this block
                        continue
                    Q[b] = opt.shrink ** 2 * Q[b]      # the last tries: the radius shrunk each
            todo = np.nonzero(~done)[0]
            if not len(todo):
                break
            seen["rounds"] += 1
            install()
            for k in (opt.confirm, opt.certify):       # the round's test, then the certificate's
                nb = k - k // 3
                rows_c = [blocks[b][rng.integers(len(blocks[b]), size=k)] for b in todo]
                Y_c = [in_ellipsoid(Q[b], rng, nb, k - nb) for b in todo]
                ok_c, adm_c = run(rows_c, Y_c)
                passed = []
                for b, y, o, a in zip(todo, Y_c, ok_c, adm_c):
                    if opt.keep_passing:
                        good[b] = np.concatenate([good[b], y[o & a]])
                    if o.all():
                        passed.append(b)
                        continue
                    seen["failed"] += int((~o).sum())
                    bad[b] = np.concatenate([bad[b], y[~o & a] / opt.margin])
                todo = np.array(passed, dtype=int)
                if not len(todo):
                    break
            done[todo] = certified[todo] = True

    if first_alone:
        certify([0])                    # the sample's own block first: without it, no branch
        if certified[0] and B > 1:
            certify(list(range(1, B)))
    else:
        certify(list(range(B)))
    forms = forms_of(True)
    for p, F in zip(pieces, forms):     # what is installed is what was certified
        sub.pieces[p].form = F
    sub.changed()
    return forms, certified, Stats(blocks=B, certified=int(certified.sum()), **seen)


def fitted_funnel(branch: Branch) -> Certificate:
    """The fitted funnels of ``branch`` (TVLQR pieces ending at flat row ``branch.target`` of
    ``branch.tree``): per piece the forms, level 1 on the rows of a certified block and 0 elsewhere;
    0 everywhere when the nominal itself fails (``stats.blocks`` 0) or the first block, the
    sample's own, is not certified."""
    if branch.tree is None:
        raise ValueError("fitted funnels need the tree: snapshot(tree, with_tree=True)")
    opt, rng, sols = branch.fitted, branch.rng, branch.sols
    sub, t_row = branch.tree.down_from(branch.target)
    first_piece = len(sub.pieces)
    sub.add_node(list(sols), [np.ones(len(s.t)) for s in sols], t_row, impacts=[True] * (len(sols) - 1))
    fl = sub.flat()
    first = int(fl.offsets[first_piece])
    name = "fitted"
    if not passes(sub, fl.x0[first][None], np.array([first]))[0]:
        return Certificate(name, [np.zeros(len(s.t)) for s in sols], stats=Stats(states=1, failed=1))
    pieces = range(first_piece, len(sub.pieces))
    blocks = _blocks(fl, pieces, opt.blocks)
    forms, certified, stats = fit_blocks(sub, pieces, blocks, [s.sol.S for s in sub.pieces[first_piece:]], rng, opt,
                                         judge=lambda c, X, r: passes(c, X, r, branch_from=first_piece))
    level = np.zeros(len(fl.t))
    for b in np.nonzero(certified)[0] if certified[0] else []:
        level[blocks[b]] = 1.0
    return Certificate(name, [level[fl.offsets[p]:fl.offsets[p + 1]] for p in pieces], forms, stats)


def fitted_basin(system, goal, rng: np.random.Generator, options: FittedOptions | None = None) -> Certificate:
    """A cycle goal's basin fitted to the gait controller's rollouts (``--goal-funnel fitted``):
    on ``goal_blocks`` blocks of the gait's rows, the same fit, tests and certificate as a
    branch's, each test state entered on its row of the gait and judged by :func:`passes` with
    the goal's own basin (its certificate promises the core).  Where a block is not certified the
    form is the basin's own, divided by its level.  The certificate: the form on the gait's rows,
    level 1 on every row."""
    opt = options or FittedOptions()
    opt = replace(opt, radius=opt.goal_radius)
    sol, rho = goal.funnel, np.asarray(goal.rho, float)
    base = sol.S / rho[:, None, None]
    chain = Chain(system, [Piece(sol, np.ones(len(rho)), 0, next_piece=0, next_index=0, impact=True,
                                 form=base.copy())], goal)
    blocks = _blocks(chain.flat(), range(1), opt.goal_blocks)
    forms, _, stats = fit_blocks(chain, range(1), blocks, [base], rng, opt, first_alone=False)
    return Certificate("rollouts into the basin (lqrtree.funnels.fitted)", [np.ones(len(rho))], forms, stats)
