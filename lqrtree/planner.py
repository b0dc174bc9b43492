"""Growing the tree (the paper's Alg. 2): sample, skip if covered, connect to the nearest node by
collocation, stabilise by TVLQR with the parent's funnel as final cost, verify, add; stop after
MAXITER consecutive samples that were covered or failed.

Each extension is a pure function of (tree snapshot, sample, seed) — :func:`extend` — so that
several can run at once in worker processes; :func:`build` keeps a sliding window of them in
flight, draws and commits them in one order that no timing changes, and so keeps a build
reproducible for a given seed and number of workers.

When to stop is a value passed in (:class:`lqrtree.stopping.StopCondition`), handed to every
extension and from there to every solve, in a worker or not; what a build needs besides its tree to
go on where it stopped is another (:class:`BuildState`, written with each checkpoint).
"""
from __future__ import annotations

import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field, asdict, fields, replace
from enum import Enum

import numpy as np

from . import __version__
from .control import GridSolution, lqr, tvlqr
from .funnels.verifiers import get_verifier
from .integrate import rk4_step
from .stopping import NEVER, StopCondition
from .systems import System, get_system
from .trajectory import Segment, Trajectory
from .trajopt import CollocationOptions, PhaseEnd, collocate
from .funnels.rollout import goal_rollout_level
from .tree import Piece, Tree
from . import verification as ver


@dataclass
class BuildOptions:
    """Everything a build depends on (stored in the tree's metadata)."""

    verifier: str = "sampling"
    seed: int = 0
    max_iter: int = 500          #: stop after this many consecutive covered-or-failed samples
    max_samples: int = 100_000   #: hard cap on samples drawn
    #: stop (not converged) after this many seconds of wall time; None: no limit
    time_limit_s: float | None = None
    max_nodes: int = 5_000
    workers: int = 1
    collocation: CollocationOptions = field(default_factory=CollocationOptions)
    verifier_options: ver.VerifierOptions = field(default_factory=ver.VerifierOptions)
    jump: str = "saltation"
    substeps: int = 4
    #: False connects covered samples too (dense trees for benchmarks; not Alg. 2)
    skip_covered: bool = True
    #: also skip samples that no funnel holds but that the tree's policy recovers by entry by
    #: simulation (:mod:`lqrtree.entry`: a candidate's model rollout walks into the goal); they
    #: count as covered (report: ``samples_recovered``), so collocation goes where the tree fails
    skip_recovered: bool = False
    #: ``simulation`` verifier on fixed-point systems (walkers: per branch), as Reist & Tedrake
    #: (2010): a new branch's funnel starts large (``sim_rho_init``, ending in its parent's
    #: slice); a sample that a funnel holds is run under the whole tree's policy, counts as
    #: covered when it reaches the goal, and otherwise is excluded from every funnel slice that
    #: held it and connected.
    #: False: each branch is falsified on its own by rollouts into its parent's slice.
    tree_falsification: bool = True
    #: samples drawn and run under the tree at once (one vectorised rollout); samples later in a
    #: block were run under the tree as it stood when the block was drawn
    falsify_block: int = 64
    #: limit-cycle goals: a branch ends this far [s] ahead (along the tree) of the nearest row,
    #: since a walker cannot stop at the point nearest to it; the leads are tried in turn until
    #: one collocation succeeds (measured on 40 region samples of the gait's tree: 0.3 s alone
    #: connects 2, these four leads 11; a failed solve takes ~0.2 s)
    leads_s: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)
    #: limit-cycle goals: "time" (the funnel indexed by the cycle's clock, lqrtree.limit_cycle)
    #: or "transverse" (indexed by phase, lqrtree.funnels.transverse; docs/transverse.md)
    goal_funnel: str = "time"
    #: walkers: where a branch whose nearest row is on the gait ends: "point" (the gait's row a
    #: lead ahead, fixed) or "phase" (anywhere on the gait within ``phase_window_s`` of that row:
    #: the end's phase is a decision variable of the collocation, then snapped to the nearest
    #: row and solved once more with that end fixed)
    goal_end: str = "point"
    #: half-width of that window [s]
    phase_window_s: float = 0.15
    #: walkers: heel strikes a branch may plan through on its way to its end
    max_strikes: int = 1
    #: walkers with the ``simulation`` verifier: what a branch's rollouts must reach, "parent"
    #: (its parent's funnel slice, Reist & Tedrake's test) or "goal" (the evaluation's success
    #: test, following the branch's chain to the gait: lqrtree.funnels.rollout)
    walker_rollouts: str = "parent"
    #: with two workers or more: W, how far behind the draws the commits may be (extension k is
    #: drawn against the tree holding the results of extensions < k - W, so W + 1 are in flight);
    #: None: 4 (workers - 1).  One worker: always 0 (see :func:`build`)
    window: int | None = None

    def to_json(self) -> dict:
        return asdict(self)


class Outcome(str, Enum):
    """How an extension ended; report.json's ``failure_reasons`` counts the failures by value."""

    ADDED = "added"
    OUTSIDE = "target outside the verified tree"
    COLLOCATION = "collocation failed"
    VERIFICATION = "verification failed"
    EMPTY = "verified funnel is empty at the sample"


@dataclass
class Extension:
    """Result of one attempt to connect a sample to the tree."""

    success: bool
    outcome: "Outcome"
    sols: list[GridSolution] | None = None
    rhos: list[np.ndarray] | None = None
    parent_row: int = -1
    timings: dict = field(default_factory=lambda: {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0})
    detail: str = ""         #: the solver's or verifier's own words, where it gave some

    @property
    def reason(self) -> str:
        return f"{self.outcome.value} ({self.detail})" if self.detail else self.outcome.value


def verify_branch(sys: System, sol: GridSolution, rho_final: float, opts: BuildOptions,
                  rng: np.random.Generator, stop: StopCondition = NEVER) -> np.ndarray:
    """rho on one branch's grid by the build's verifier (:func:`lqrtree.funnels.verifiers.get_verifier`)."""
    if _falsifies(sys, opts):
        # falsified later by the samples it holds (see BuildOptions.tree_falsification)
        rho = np.full(len(sol.t), opts.verifier_options.sim_rho_init)
        rho[-1] = rho_final
        return rho
    return get_verifier(opts.verifier).branch(sys, sol, rho_final, opts.verifier_options, rng, stop)


def _falsifies(sys: System, opts: BuildOptions) -> bool:
    # not on walkers: measured (seed 0, 600 s, 203 nodes), 2 of 961 samples reached the cycle under
    # the tree and 1000 evaluation states gave success 0.002 against 0.124 for the gait's own
    # controller: large fresh funnels around a gait take every state off it
    return get_verifier(opts.verifier).falsifies_by_tree and opts.tree_falsification and not sys.hybrid


def _to_goal(sys: System, opts: BuildOptions) -> bool:
    # walkers' branches certified by rollouts to the goal (lqrtree.funnels.rollout)
    if opts.walker_rollouts not in ("parent", "goal"):
        raise ValueError(f"unknown walker_rollouts {opts.walker_rollouts!r} (parent or goal)")
    return bool(sys.hybrid) and get_verifier(opts.verifier).falsifies_by_tree and opts.walker_rollouts == "goal"


def goal_tree(sys: System, opts: BuildOptions, rng: np.random.Generator) -> Tree:
    """A tree holding only the goal: the LQR at the fixed point and its region of attraction."""
    if sys.x_goal is None:
        # a limit cycle: one piece that hands over to itself through the impact; its core is
        # certified on the return map (by rollouts; with the sos verifier also by SoS on the
        # return map's Taylor model) and its basin by rollouts into the core (lqrtree.limit_cycle)
        from .limit_cycle import goal_cycle, transverse_goal
        seed = int(rng.integers(2**31))
        if opts.goal_funnel not in ("time", "transverse"):
            raise ValueError(f"unknown goal_funnel {opts.goal_funnel!r} (time or transverse)")
        if opts.goal_funnel == "transverse":
            return transverse_goal(sys, seed=seed).tree()
        return goal_cycle(sys, verifier_options=opts.verifier_options, seed=seed,
                          verifier=opts.verifier).tree()
    xg, ug = sys.x_goal, sys.u_goal
    K, S = lqr(sys, xg, ug)
    rho = get_verifier(opts.verifier).goal(sys, xg, ug, S, K, opts.verifier_options, rng)
    two = lambda a: np.stack([a, a])
    sol = GridSolution(np.array([0.0, 1.0]), two(xg), two(ug), np.zeros((2, sys.n)), two(S),
                       np.zeros((2, sys.n, sys.n)), two(K))
    return Tree(sys, [Piece(sol, np.array([rho, rho]), 0, next_piece=0, next_index=0, stationary=True)])


def alternative_starts(sys: System, start: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
    """The start with one wrapped angle shifted by a full turn, the shorter way round first: the
    same physical state, whose straight-line guess to the target goes round the other side."""
    out = []
    for i in np.flatnonzero(sys.wrap_mask):
        first = 1.0 if start[i] <= target[i] else -1.0
        for sign in (first, -first):
            alt = np.array(start, dtype=float, copy=True)
            alt[i] += sign * 2 * np.pi
            out.append(alt)
    return out


def consistent_nominal(sys: System, sols: list[GridSolution], target: np.ndarray, S_end: np.ndarray,
                       rho_end: float) -> tuple[list[GridSolution], float]:
    """The closed-loop rollout (RK4 on the TVLQR grid, saturated TVLQR about the collocation
    solution, gains and nominal linear between grid points) as the nominal, with its TVLQR.

    Its grid states satisfy xdot = f(x, u) exactly, so the verifier sees no drift of the nominal
    from the interpolant's defects.  It ends a little off the connection point: the end level
    shrinks to (sqrt(rho_end) - |x_end - target|_S)^2, whose ellipsoid (same S) lies inside the
    parent's.  One continuous segment only (fixed-point trees)."""
    sol = sols[0]
    G = len(sol.t)
    X = np.empty_like(sol.x0)
    U = np.empty_like(sol.u0)
    X[0] = sol.x0[0]
    x = X[0].copy()
    for k in range(G - 1):
        h = sol.t[k + 1] - sol.t[k]

        def control(xx, a):
            x0 = (1 - a) * sol.x0[k] + a * sol.x0[k + 1]
            u0 = (1 - a) * sol.u0[k] + a * sol.u0[k + 1]
            Kk = (1 - a) * sol.K[k] + a * sol.K[k + 1]
            return sys.saturate(u0 - Kk @ sys.wrap(xx - x0))

        U[k] = control(x, 0.0)
        x = rk4_step(lambda xx, a: sys.f(xx, control(xx, a)), x, h)
        X[k + 1] = x
    U[-1] = sys.saturate(sol.u0[-1] - sol.K[-1] @ sys.wrap(X[-1] - sol.x0[-1]))
    miss = sys.wrap(X[-1] - target)
    shrunk = max(0.0, np.sqrt(rho_end) - np.sqrt(max(float(miss @ S_end @ miss), 0.0))) ** 2
    seg = Segment(sol.t.copy(), X, U, sys.f(X, U))
    return tvlqr(sys, Trajectory([seg]), S_end, substeps=1), shrunk


def extend(sys: System, x0: np.ndarray, S: np.ndarray, rho: np.ndarray, rows: np.ndarray,
           x_s: np.ndarray, seed, opts: BuildOptions, links: "TreeLinks | None" = None,
           stop: StopCondition = NEVER) -> Extension:
    """Try to connect sample ``x_s`` to the tree given by its rows (x0, S, rho) — a snapshot.

    Returns the new branch (TVLQR grid and verified rho) ending at the nearest row, or the
    reason it failed.  Never raises for planning failures.  Every solve ends once ``stop``
    holds (the result is then a failure, which the build discards).
    """
    if links is not None:
        return _extend_hybrid(sys, x0, S, rho, rows, x_s, seed, opts, links, stop)
    rng = np.random.default_rng(seed)
    tm = {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0}
    d = sys.wrap(x_s - x0)
    cost = np.einsum("ki,kij,kj->k", d, S, d)
    j = int(np.argmin(cost))
    target = x0[j]
    start = target + sys.wrap(x_s - target)
    t = time.perf_counter()
    res = collocate(sys, start, target, options=opts.collocation, rng=rng, abort=stop)
    if not res.success and opts.collocation.alternative_windings:
        for alt in alternative_starts(sys, start, target):
            if stop():
                break
            res = collocate(sys, alt, target, options=opts.collocation, rng=rng, abort=stop)
            if res.success:
                break
    tm["trajopt"] = time.perf_counter() - t
    if not res.success:
        return Extension(False, Outcome.COLLOCATION, timings=tm, detail=str(res.status))
    t = time.perf_counter()
    sols = tvlqr(sys, res.trajectory, S[j], substeps=opts.substeps, jump=opts.jump)
    rho_end = float(rho[j])
    if opts.collocation.closed_loop_nominal:
        # the rollout's end misses the connection point a little; where that would cost more
        # than 3/4 of the end level, the collocation solution itself is verified instead
        cl_sols, cl_rho = consistent_nominal(sys, sols, target, S[j], rho_end)
        if cl_rho >= 0.25 * rho_end:
            sols, rho_end = cl_sols, cl_rho
    tm["tvlqr"] = time.perf_counter() - t
    t = time.perf_counter()
    try:
        r = verify_branch(sys, sols[0], rho_end, opts, rng, stop)
    except Exception as exc:  # a numerically failed program rejects the branch, not the build
        tm["verify"] = time.perf_counter() - t
        return Extension(False, Outcome.VERIFICATION, timings=tm, detail=f"{type(exc).__name__}: {exc}")
    tm["verify"] = time.perf_counter() - t
    if not r[0] > opts.verifier_options.rho_floor:
        return Extension(False, Outcome.EMPTY, timings=tm)
    return Extension(True, Outcome.ADDED, [sols[0]], [r], int(rows[j]), tm)


@dataclass(frozen=True)
class TreeLinks:
    """What a walker's extension follows along the tree: its flat rows (as :class:`FlatTree`) and,
    per piece, where it hands over (``next_piece``, ``next_index``) and whether by a strike; the
    tree itself only for the rollout certificate (:mod:`lqrtree.funnels.rollout`), since every
    extension's arguments are pickled to its worker."""

    tree: Tree | None
    offsets: np.ndarray
    t: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    xd0: np.ndarray
    S: np.ndarray
    rho: np.ndarray
    next_piece: np.ndarray
    next_index: np.ndarray
    impact: np.ndarray


def snapshot(tree: Tree, with_tree: bool = False):
    """What an extension needs of the tree (:func:`extend`'s arguments after the system): the
    rows with a funnel (x0, S, rho, their flat row numbers) and, for walkers, the ``links`` that
    :func:`advance` and :func:`tree_guess` follow along the tree (``with_tree``: and the tree,
    which branches certified by rollouts to the goal are run under)."""
    fl = tree.flat()
    rows = np.nonzero(fl.rho > 0)[0]
    snap = (fl.x0[rows], fl.S[rows], fl.rho[rows], rows)
    if not tree.system.hybrid:
        return snap
    # walkers plan onto a point ahead along the tree, so they need its chains of pieces too
    links = TreeLinks(tree.copy() if with_tree else None,      # a copy: the build's tree grows on
                      fl.offsets, fl.t, fl.x0, fl.u0, fl.xd0, fl.S, fl.rho,
                      np.array([p.next_piece for p in tree.pieces]),
                      np.array([p.next_index for p in tree.pieces]),
                      np.array([p.impact for p in tree.pieces]))
    return snap + (links,)


def advance(links: TreeLinks, row: int, lead: float, max_impacts: int = 1):
    """Follow the tree from flat row ``row`` for ``lead`` seconds: (target row, the rows passed —
    one list of (first, last) row ranges per mode —, impacts crossed), stopping early rather than
    crossing one impact more than ``max_impacts``.  A branch's end hands over to its parent's
    row and the walk goes on there (stopping at a branch's end made every sample nearest to it
    try that one point only, which was measured to fail in ~0.02 s nearly always)."""
    offs = links.offsets
    piece = int(np.searchsorted(offs, row, side="right") - 1)
    path, impacts, left, r = [[]], 0, lead, row
    while True:
        end = offs[piece + 1] - 1
        t_end = links.t[end]
        if links.t[r] + left <= t_end:
            target = r + int(np.searchsorted(links.t[r:end + 1], links.t[r] + left))
            target = min(target, end)
            path[-1].append((r, target))
            return target, path, impacts
        path[-1].append((r, end))
        if links.impact[piece]:
            if impacts >= max_impacts:
                return end, path, impacts
            impacts += 1
            path.append([])
        left -= t_end - links.t[r]
        nxt = int(links.next_piece[piece])
        r = offs[nxt] + int(links.next_index[piece])
        piece = nxt


def tree_guess(sys: System, links: TreeLinks, path, x_s: np.ndarray) -> Trajectory:
    """An initial guess that walks: the tree's own motion along ``path`` (one segment per mode,
    its pieces joined where a branch hands over to its parent), offset by the sample's deviation
    fading out over the first segment."""
    segs, t0 = [], 0.0
    for i, ranges in enumerate(path):
        idx = np.concatenate([np.arange(a, b + 1)[(k > 0):] for k, (a, b) in enumerate(ranges)])
        if len(idx) < 2:
            idx = np.array([idx[0], idx[0]])
        # each range's clock continues from the previous one's end
        dt = np.concatenate([np.diff(links.t[np.arange(a, b + 1)]) for a, b in ranges])
        t = t0 + np.concatenate([[0.0], np.cumsum(dt)])[:len(idx)]
        if len(t) < len(idx) or t[-1] <= t[0]:
            t = t0 + np.linspace(0, 0.02, len(idx))
        X = links.x0[idx].copy()
        if i == 0:
            X += (1 - (t - t[0]) / (t[-1] - t[0]))[:, None] * sys.wrap(x_s - X[0])[None]
        U = links.u0[idx]
        segs.append(Segment(t, X, U, sys.f(X, U)))
        t0 = t[-1]
    return Trajectory(segs)


def _gait_curve(links: TreeLinks):
    """The gait (the goal's piece, flat rows offsets[0]..offsets[1]) as a C1 curve of its clock:
    cubic Hermite through the rows' states and velocities (the policy's own interpolant)."""
    from scipy.interpolate import CubicHermiteSpline
    a, b = int(links.offsets[0]), int(links.offsets[1])
    spline = CubicHermiteSpline(links.t[a:b], links.x0[a:b], links.xd0[a:b], axis=0)
    slope = spline.derivative()
    return (a, b), lambda tau: (spline(tau), slope(tau))


def _plan_hybrid(sys: System, links, j: int, x_s, rng, opts: BuildOptions, stop: StopCondition):
    """Collocation from ``x_s`` to the tree ahead of flat row ``j``: the first of ``opts.leads_s``
    whose solve succeeds.  Returns (result or None, target row).  A target on the gait
    (``goal_end == "phase"``) frees the end within the phase window around it."""
    a, b = int(links.offsets[0]), int(links.offsets[1])
    curve = None
    tried, res, target = set(), None, -1
    for lead in opts.leads_s:
        target, path, impacts = advance(links, j, lead, max_impacts=opts.max_strikes)
        if target in tried or links.rho[target] <= 0:
            continue                     # the tree ends before this lead, or outside its funnels
        tried.add(target)
        guess = tree_guess(sys, links, path, x_s)
        if opts.goal_end != "phase" or not a <= target < b:
            res = collocate(sys, x_s, links.x0[target], impacts=impacts, options=opts.collocation,
                            rng=rng, guess=guess, abort=stop)
        else:
            if curve is None:
                _, curve = _gait_curve(links)
            tg, w = links.t[a:b], opts.phase_window_s
            end = PhaseEnd(curve, max(tg[0], tg[target - a] - w), min(tg[-1], tg[target - a] + w),
                           float(tg[target - a]))
            res = collocate(sys, x_s, None, impacts=impacts, options=opts.collocation, rng=rng,
                            guess=guess, abort=stop, end_phase=end)
            if res.success:
                # the tree links rows: snap the end to the gait's nearest row, solve once more
                target = a + int(np.argmin(np.abs(tg - res.info["end_phase"])))
                res = collocate(sys, x_s, links.x0[target], impacts=impacts,
                                options=opts.collocation, rng=rng, guess=res.trajectory, abort=stop)
        if res.success or stop():
            break
    return res, target


def _extend_hybrid(sys: System, x0, S, rho, rows, x_s, seed, opts: BuildOptions, links,
                   stop: StopCondition = NEVER) -> Extension:
    """A walker's extension: nearest row by V / rho, a target ``opts.leads_s`` ahead of it along the
    tree (the first lead whose collocation succeeds; on the gait optionally anywhere near it,
    ``opts.goal_end``), hybrid collocation through the impacts on the way (up to
    ``opts.max_strikes``; impact times free), the tree's motion as the first guess, TVLQR with the
    jump, and the funnels verified backwards — through the impact by
    :func:`lqrtree.verification.hybrid_rho`."""
    rng = np.random.default_rng(seed)
    tm = {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0}
    d = sys.wrap(x_s - x0)
    ratio = np.einsum("ki,kij,kj->k", d, S, d) / rho
    j = int(rows[int(np.argmin(ratio))])
    t = time.perf_counter()
    res, target = _plan_hybrid(sys, links, j, x_s, rng, opts, stop)
    tm["trajopt"] = time.perf_counter() - t
    if res is None:
        return Extension(False, Outcome.OUTSIDE, timings=tm)
    if not res.success:
        return Extension(False, Outcome.COLLOCATION, timings=tm, detail=str(res.status))
    t = time.perf_counter()
    sols = tvlqr(sys, res.trajectory, links.S[target], substeps=opts.substeps, jump=opts.jump)
    tm["tvlqr"] = time.perf_counter() - t
    t = time.perf_counter()
    vo = opts.verifier_options
    if _to_goal(sys, opts):
        if links.tree is None:
            raise ValueError("rollouts to the goal need the tree: snapshot(tree, with_tree=True)")
        level, _ = goal_rollout_level(links.tree, sols, target, rng)
        tm["verify"] = time.perf_counter() - t
        if not level > 0:
            return Extension(False, Outcome.EMPTY, timings=tm)
        return Extension(True, Outcome.ADDED, sols, [np.full(len(s.t), level) for s in sols], int(target), tm)
    try:
        rhos = [None] * len(sols)
        rhos[-1] = verify_branch(sys, sols[-1], float(links.rho[target]), opts, rng, stop)
        for i in range(len(sols) - 2, -1, -1):
            if not rhos[i + 1][0] > vo.rho_floor:
                break
            rhos[i] = ver.hybrid_rho(sys, sols[i], sols[i + 1], rhos[i + 1], vo, rng,
                                     (vo.rho_floor, 1e3 * float(rhos[i + 1][0])),
                                     piece_rho=lambda sol, c: verify_branch(sys, sol, c, opts, rng, stop),
                                     jump_ok=get_verifier(opts.verifier).jump_ok, stop=stop)
    except Exception as exc:
        tm["verify"] = time.perf_counter() - t
        return Extension(False, Outcome.VERIFICATION, timings=tm, detail=f"{type(exc).__name__}: {exc}")
    tm["verify"] = time.perf_counter() - t
    if any(r is None for r in rhos) or not rhos[0][0] > vo.rho_floor:
        return Extension(False, Outcome.EMPTY, timings=tm)
    return Extension(True, Outcome.ADDED, sols, rhos, int(target), tm)


@dataclass
class BuildReport:
    system: str
    verifier: str
    seed: int
    samples: int = 0
    nodes: int = 1
    converged: bool = False
    interrupted: bool = False
    wall_time_s: float = 0.0
    time_breakdown_s: dict = field(default_factory=lambda: {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0, "other": 0.0})
    samples_inside: int = 0
    samples_recovered: int = 0
    samples_failed: int = 0
    #: samples held by a funnel whose rollout under the tree missed the goal (simulation verifier)
    samples_falsified: int = 0
    failure_reasons: dict = field(default_factory=dict)
    version: str = __version__

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class BuildState:
    """What a build needs besides its tree to go on exactly where it stopped, taken at a commit
    (see :func:`build`): the sampler's random state, the run of consecutive covered-or-failed
    samples, the report's counters and (tree falsification) the drawn samples not yet used, all
    as they were before the first draw not committed; and, per draw beyond the last commit (in
    flight when the state was taken), what a resume needs to make it again as it was first made:
    how many pieces the tree had then, and the streak's bound then.  A resumed build makes those
    draws again from the saved random state, so it draws the same samples with the same seeds
    against the same trees as one that never stopped.  JSON-able: it is written beside tree.npz
    with every checkpoint; the tree written with it holds no effect of the draws beyond its
    commit (their exclusions are taken back)."""

    rng_state: dict
    streak: int
    report: dict
    queue: list = field(default_factory=list)    #: [x, held, reached] per drawn sample
    replay: list = field(default_factory=list)   #: [pieces, bound] per draw beyond the last commit

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "BuildState":
        return cls(d["rng_state"], int(d["streak"]), dict(d["report"]), list(d.get("queue", [])),
                   [[int(n), int(b)] for n, b in d.get("replay", [])])


def _report_from(d: dict) -> BuildReport:
    names = {f.name for f in fields(BuildReport)}
    rep = BuildReport(**{k: v for k, v in d.items() if k in names})
    rep.converged = rep.interrupted = False
    return rep


def window(opts: BuildOptions) -> int:
    """W, how far behind the draws the commits may be: extension k is drawn once the results of
    extensions < k − W are committed (:func:`build`).  0 with one worker: every sample sees every
    commit before it."""
    if opts.workers <= 1:
        return 0
    w = 4 * (opts.workers - 1) if opts.window is None else int(opts.window)
    if w < 0:
        raise ValueError(f"window must be >= 0, got {opts.window}")
    return w


def build(system: System | str, opts: BuildOptions | None = None, *, progress=None,
          checkpoint=None, checkpoint_every_s: float = 30.0, goal: Tree | None = None,
          resume: tuple[Tree, BuildState] | None = None, stop: StopCondition | None = None,
          executor: str | None = None, address: str | None = None,
          pool=None) -> tuple[Tree, BuildReport]:
    """Grow a tree (Alg. 2).  ``progress(report, streak, max_iter)`` is called after each commit
    of an extension; ``checkpoint(tree, report, state)`` now and then (after a commit) and at the
    end, with the :class:`BuildState` to resume from.  Ctrl-C stops cleanly: the partial tree and
    its report are returned with ``interrupted=True``.  ``goal``: a tree holding only the goal, as
    :func:`goal_tree` makes it, to grow from instead of making one (a walker's goal takes about
    two minutes).  ``resume``: a checkpoint's (tree, state) to go on from.  ``stop``: when to
    end (default: ``opts.time_limit_s`` from now, or the first Ctrl-C); on a resumed build the
    time limit counts from the resume, and the report's ``wall_time_s`` adds up all runs.
    ``executor``/``address``: where the workers run (:func:`lqrtree.parallel.make_executor`);
    ``pool``: an executor already started for ``opts.workers`` (used, not closed).

    The draws and the commits form one sequence that no timing changes (a sliding window of
    W = :func:`window` extensions):

    * The samples are drawn in order, each one's skip test (``tree.contains``, entry by
      simulation, or the falsification queue's verdict) made against the tree as it stands when
      it is drawn.  A sample to connect is an *extension*, numbered k = 0, 1, … in draw order;
      the covered samples drawn before it go with it (an *entry*).
    * The parent draws entries while fewer than W + 1 extensions are uncommitted, then commits
      the oldest entry — waiting for its extension's result, which may come back before or after
      the others' — and draws again.  So extension k's entry is drawn, and its tree snapshot
      taken, right after extension k − W − 1 is committed: against the tree holding the results
      of exactly the extensions < k − W.  Results are committed strictly in draw order (one that
      comes back early waits in the pool), by the rule of :meth:`_Run.commit`: a successful
      branch whose sample a funnel now holds counts as inside, not added.
    * The report's counters and the streak of consecutive covered-or-failed samples count a
      sample when it is committed.  The draws stop, until a commit says more, while the streak
      would reach MAXITER if every uncommitted sample failed, once ``max_samples`` are drawn, and
      once the tree has ``max_nodes``; the build ends at the first commit that reaches MAXITER or
      ``max_nodes``, or when nothing is left to draw or commit.
    * Tree falsification: a sample is excluded from the funnels that hold it when it is drawn
      (before its snapshot), and the queue is refilled, against the tree as it stands then, when
      an entry starts on an empty one; an entry ends when the queue runs out.

    With one worker (W = 0) each entry is drawn after the previous one is committed: the tree
    of a batch of one, as before.  A checkpoint is taken after a commit; the draws beyond it are
    made again on resume (:class:`BuildState`).  A stop (time limit, Ctrl-C) discards what was
    not committed: the results in flight, their draws (their exclusions taken back) and their
    counts."""
    sys = get_system(system) if isinstance(system, str) else system
    opts = opts or BuildOptions()
    get_verifier(opts.verifier)          # an unknown name is an error before any work
    lag = window(opts)
    t_start = time.perf_counter()        # the report's wall time counts the workers' start too
    if stop is None:
        stop = StopCondition.after(opts.time_limit_s)
    from .parallel import make_executor
    own_pool = pool is None
    if own_pool:
        pool = make_executor(opts.workers, executor, address)
        # the workers start (imports, ~1 s each) while this process makes the goal or reads its
        # state (a pool passed in is the caller's to warm)
        pool.warm(block=False)
    try:
        run = (_Run.resumed(sys, opts, *resume, t_start=t_start) if resume is not None
               else _Run.fresh(sys, opts, goal, t_start=t_start))
    except BaseException:
        if own_pool:
            pool.close()
        raise
    run.stop, run.pool = stop, pool
    run.tree.meta = {**run.tree.meta, "build_options": opts.to_json(), "system_description": sys.describe()}
    if run.falsify:
        run.tree.meta["lookup"] = "cost_to_go"     # see BatchPolicy.lookup
    if _to_goal(sys, opts):
        run.tree.meta["branch_funnels"] = "rollouts to the goal"   # see BatchPolicy.commit
    if checkpoint is not None and resume is None:   # the goal alone is already a usable tree
        run.save(checkpoint)
    last_ck = time.perf_counter()
    previous = _catch_sigint(stop)
    try:
        run.redraw(pool)
        while True:
            run.fill(pool, lag)
            if not run.pending:
                break
            entry, ext = run.pending[0], None
            if entry.x_s is not None:
                if not pool.wait(entry.handle, stop):
                    break                # interrupted or out of time: what is in flight does not count
                ext = pool.result(entry.handle)
                if stop():
                    break
            run.commit(ext)
            if progress is not None and ext is not None:
                progress(run.rep, run.streak, opts.max_iter)
            if run.streak >= opts.max_iter or run.tree.n_nodes >= opts.max_nodes:
                break
            if checkpoint is not None and time.perf_counter() - last_ck > checkpoint_every_s:
                run.save(checkpoint)
                last_ck = time.perf_counter()
        run.rep.converged = run.streak >= opts.max_iter
    except KeyboardInterrupt:
        run.rep.interrupted = True
    finally:
        if own_pool:
            pool.close()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    run.discard()
    if stop.interrupted:
        run.rep.interrupted = True
        run.rep.converged = False
    run.rep.nodes = run.tree.n_nodes
    if checkpoint is not None:
        run.save(checkpoint)
    else:
        _finish(run.rep, run.t_start)
        run.tree.meta["build_report"] = run.rep.to_json()
    return run.tree, run.rep


def _catch_sigint(stop: StopCondition):
    """In the main thread, the first Ctrl-C sets ``stop``'s interrupt (the build ends after the
    commit under way) and a second one stops right now; returns the handler it replaced (None:
    none set)."""
    if threading.current_thread() is not threading.main_thread() or stop.interrupt is None:
        return None

    def on_sigint(signum, frame):
        if stop.interrupted:             # a second Ctrl-C: stop right now
            raise KeyboardInterrupt
        stop.interrupt.set()
    return signal.signal(signal.SIGINT, on_sigint)


def _extension(ctx: tuple, x_s: np.ndarray, seed) -> Extension:
    """One extension task: ``ctx`` is what every task of one tree version shares (the system, the
    snapshot, the options, the links, the stop condition), sent to each worker once."""
    sys, x0, S, rho, rows, opts, links, stop = ctx
    return extend(sys, x0, S, rho, rows, x_s, seed, opts, links, stop)


@dataclass
class _Entry:
    """The samples of one draw step: the covered ones drawn before the next sample to connect,
    then that sample (``x_s``; None when the step ended before one, see :func:`build`)."""

    before: tuple                #: (random state, falsification queue) before its first draw
    n_pieces: int                #: the tree's pieces when it was drawn (a resume draws it on those)
    bound: int                   #: the streak's bound when it was drawn
    covered: list = field(default_factory=list)   #: "inside" or "recovered" per covered sample
    x_s: np.ndarray | None = None
    seed: list | None = None
    falsified: bool = False      #: held by a funnel whose rollout missed the goal
    #: (piece, index, level before) of each funnel row its exclusion shrank
    undo: list = field(default_factory=list)
    handle: object = None        #: the executor's handle of its extension

    @property
    def samples(self) -> int:
        return len(self.covered) + (self.x_s is not None)


@dataclass
class _Run:
    """A build under way: its tree, report, sampler and the run of consecutive covered-or-failed
    samples (what :class:`BuildState` saves), (tree falsification) the drawn samples with their
    rollouts' verdicts not yet used, and the entries drawn and not yet committed."""

    sys: System
    opts: BuildOptions
    tree: Tree
    rep: BuildReport
    rng: np.random.Generator
    streak: int
    queue: deque
    t_start: float
    #: draws beyond the resumed checkpoint's last commit, to make again ([pieces, bound] each)
    replay: list = field(default_factory=list)
    #: the policy that :meth:`_recovered` asks, kept while the tree's flat arrays are the same
    entry_policy: object = None
    stop: StopCondition = NEVER
    pool: object = None                  #: the build's executor (falsification blocks share it)

    def __post_init__(self):
        self.falsify = _falsifies(self.sys, self.opts)
        self.pending = deque()           #: entries drawn, not committed, in draw order
        self.drawn = self.rep.samples    #: samples drawn, committed or not
        self.bound = self.streak         #: the streak if every uncommitted sample failed
        self.version = 0                 #: counts the tree's changes (the snapshot's key)
        self._snap = None                #: (version, the shared snapshot of the tree then)
        self._tree_snap = None           #: ((tree, version), the shared tree then)

    @classmethod
    def fresh(cls, sys: System, opts: BuildOptions, goal: Tree | None, t_start: float | None = None) -> "_Run":
        t_start = time.perf_counter() if t_start is None else t_start
        rep = BuildReport(sys.name, opts.verifier, opts.seed)
        tv = time.perf_counter()
        if goal is not None:
            tree = goal.copy()
        else:
            tree = goal_tree(sys, opts, np.random.default_rng([opts.seed, 2**31]))
        rep.time_breakdown_s["verify"] += time.perf_counter() - tv
        return cls(sys, opts, tree, rep, np.random.default_rng(opts.seed), 0, deque(), t_start)

    @classmethod
    def resumed(cls, sys: System, opts: BuildOptions, tree: Tree, state: BuildState,
                t_start: float | None = None) -> "_Run":
        rng = np.random.default_rng(opts.seed)
        rep = _report_from(state.report)
        rng.bit_generator.state = state.rng_state
        queue = deque((np.array(x, float), bool(h), bool(r)) for x, h, r in state.queue)
        t_start = time.perf_counter() if t_start is None else t_start
        return cls(sys, opts, tree.copy(), rep, rng, state.streak, queue, t_start - rep.wall_time_s,
                   replay=[list(r) for r in state.replay])

    # ---- checkpoints --------------------------------------------------------------------------
    def committed_tree(self) -> Tree:
        """The tree without the effects of the entries not committed (their exclusions)."""
        undo = [u for e in self.pending for u in e.undo]
        if not undo:
            return self.tree
        tree = self.tree.copy()
        for piece, index, level in reversed(undo):
            tree.pieces[piece].rho[index] = level
        return tree

    def state(self) -> BuildState:
        if self.pending:
            rng_state, queue = self.pending[0].before
        else:
            rng_state, queue = self.rng.bit_generator.state, list(self.queue)
        return BuildState(rng_state, self.streak, self.rep.to_json(),
                          [[x.tolist(), bool(h), bool(r)] for x, h, r in queue],
                          [[e.n_pieces, e.bound] for e in self.pending])

    def save(self, checkpoint) -> None:
        _finish(self.rep, self.t_start)
        self.tree.meta["build_report"] = self.rep.to_json()
        checkpoint(self.committed_tree(), self.rep, self.state())

    def discard(self) -> None:
        """Take back the entries not committed: the sampler's and the queue's state before them,
        their exclusions."""
        if not self.pending:
            return
        self.tree = self.committed_tree()
        rng_state, queue = self.pending[0].before
        self.rng.bit_generator.state = rng_state
        self.queue = deque(queue)
        self.pending.clear()
        self.drawn, self.bound = self.rep.samples, self.streak
        self.version += 1

    # ---- drawing ------------------------------------------------------------------------------
    def refill(self, tree: Tree) -> None:
        t = time.perf_counter()
        # workers with no extension to run (the build's tail, where nearly every sample is
        # covered) roll out a share of the block; each loop's verdict is the same wherever it runs
        idle = 0
        if self.pool is not None and self.pool.size > 1:
            idle = self.pool.size - self.pool.running([e.handle for e in self.pending if e.x_s is not None])
        shared = None
        if idle > 0:
            from .parallel import Shared
            if self._tree_snap is None or self._tree_snap[0] != (id(tree), self.version):
                self._tree_snap = ((id(tree), self.version), Shared(tree))   # sent once per version
            shared = self._tree_snap[1]
        self.queue.extend(_falsification_block(tree, self.sys, self.rng, self.opts.falsify_block,
                                               self.pool, idle, shared))
        self.rep.time_breakdown_s["verify"] += time.perf_counter() - t

    def _recovered(self, tree: Tree, x_s: np.ndarray) -> bool:
        """Whether entry by simulation finds a chain of the tree that walks x_s into the goal."""
        from .entry import choose
        from .policy import BatchPolicy
        t = time.perf_counter()
        pol = self.entry_policy
        if pol is None or pol.fl is not tree.flat():
            pol = self.entry_policy = BatchPolicy(tree, entry=True)
        pol.reset(1)
        found = bool(choose(pol, x_s[None], 0.0, pol.entry_options)[1][0])
        self.rep.time_breakdown_s["verify"] += time.perf_counter() - t
        return found

    def _exclude(self, tree: Tree, x_s: np.ndarray) -> list:
        """Exclude x_s from the funnels that hold it; returns how to take that back."""
        fl = tree.flat()
        undo = [(int(fl.piece[r]), int(fl.index[r]), float(fl.rho[r])) for r in tree.containing(x_s)]
        tree.exclude(x_s, self.opts.verifier_options.shrink)
        self.version += 1
        return undo

    def draw(self, tree: Tree, bound: int) -> _Entry:
        """One entry drawn against ``tree``: samples from the sampling region, skipped when covered,
        or (tree falsification) taken from the queue, the held ones that the tree took to the goal
        counted as covered and the others excluded from the funnels that held them; up to the first
        sample to connect, with its extension seed.  It ends before one once ``bound`` (the streak
        if every uncommitted sample failed) reaches MAXITER, or ``max_samples`` are drawn, or
        (tree falsification) the queue runs out."""
        opts, rng = self.opts, self.rng
        e = _Entry((rng.bit_generator.state, list(self.queue)), len(tree.pieces), bound)
        if self.falsify and not self.queue:
            self.refill(tree)
        while self.drawn < opts.max_samples:
            if self.falsify:
                if not self.queue:
                    break
                x_s, held, reached = self.queue.popleft()
                self.drawn += 1
                kind = "inside" if held and reached else None
                if held and not reached:
                    e.falsified = True
                    e.undo = self._exclude(tree, x_s)
            else:
                x_s = self.sys.sample_states(self.sys.sample_region, rng)
                self.drawn += 1
                kind = None
                if opts.skip_covered and tree.contains(x_s):
                    kind = "inside"
                elif opts.skip_recovered and self._recovered(tree, x_s):
                    kind = "recovered"
            if kind is None:
                e.x_s, e.seed = x_s, [opts.seed, self.drawn]
                break
            e.covered.append(kind)
            bound += 1
            if bound >= opts.max_iter:
                break
        return e

    def _shared(self, tree: Tree):
        """The snapshot every extension drawn against ``tree`` takes, made once per tree version."""
        from .parallel import Shared
        if tree is self.tree and self._snap is not None and self._snap[0] == self.version:
            return self._snap[1]
        snap = snapshot(tree, with_tree=_to_goal(self.sys, self.opts))
        links = snap[4] if len(snap) > 4 else None     # only walkers' snapshots carry links
        shared = Shared((self.sys, *snap[:4], self.opts, links, self.stop))
        if tree is self.tree:
            self._snap = (self.version, shared)
        return shared

    def _push(self, pool, tree: Tree, e: _Entry) -> None:
        self.pending.append(e)
        if e.x_s is not None:
            e.handle = pool.submit(_extension, self._shared(tree), e.x_s, e.seed)

    def fill(self, pool, lag: int) -> None:
        """Draw entries, and submit their extensions, while fewer than ``lag + 1`` extensions are
        uncommitted and the build may draw (see :func:`build`)."""
        opts = self.opts
        while (sum(e.x_s is not None for e in self.pending) <= lag and self.drawn < opts.max_samples
               and self.bound < opts.max_iter and self.tree.n_nodes < opts.max_nodes and not self.stop()):
            e = self.draw(self.tree, self.bound)
            self.bound += e.samples
            self._push(pool, self.tree, e)

    def redraw(self, pool) -> None:
        """A resumed build's draws that were in flight at its checkpoint, made again as they were
        first made: each against the tree's first pieces as they were then (the checkpoint's tree
        holds none of these draws' exclusions), with the streak's bound it had then."""
        if not self.replay:
            return
        excluded = False
        for n, bound in self.replay:
            # the tree as it stood then (a commit only ever adds pieces at the end), sharing them
            t = self.tree
            view = Tree(t.system, t.pieces[:n], t.meta, t.core, t.transverse)
            e = self.draw(view, bound)
            excluded |= bool(e.undo)
            self._push(pool, view, e)
        if excluded:
            # the exclusions changed pieces the tree shares with the views: a fresh flat view
            self.tree = replace(self.tree)
            self.version += 1
        self.replay = []
        self.bound = self.streak + sum(e.samples for e in self.pending)

    # ---- committing ---------------------------------------------------------------------------
    def commit(self, ext: Extension | None) -> None:
        """The oldest entry, with its extension's result: its covered samples counted, its branch
        added (a branch planned against an older snapshot is still valid: the tree only grows) or
        its failure counted."""
        e = self.pending.popleft()
        opts, rep, tree = self.opts, self.rep, self.tree
        for kind in e.covered:
            rep.samples += 1
            if kind == "recovered":
                rep.samples_recovered += 1
            else:
                rep.samples_inside += 1
            self.streak += 1
        if e.x_s is not None:
            rep.samples += 1
            if e.falsified:
                rep.samples_falsified += 1
            for k, v in ext.timings.items():
                rep.time_breakdown_s[k] += v
            if ext.success and (self.falsify or not (opts.skip_covered and tree.contains(e.x_s))):
                tree.add_node(ext.sols, ext.rhos, ext.parent_row,
                              impacts=[True] * (len(ext.sols) - 1))
                self.version += 1
                self.streak = 0
            elif ext.success:
                rep.samples_inside += 1
                self.streak += 1
            else:
                rep.samples_failed += 1
                key = ext.outcome.value
                rep.failure_reasons[key] = rep.failure_reasons.get(key, 0) + 1
                self.streak += 1
        rep.nodes = tree.n_nodes
        self.bound = self.streak + sum(p.samples for p in self.pending)


def _reach(tree: Tree, X: np.ndarray) -> np.ndarray:
    """Whether the tree's policy takes each state to the goal (one vectorised rollout, the
    evaluation's horizon and success test; each loop's verdict is its own)."""
    from .evaluation import goal_success, rollouts
    return goal_success(tree, rollouts(tree, X))


def _falsification_block(tree: Tree, sys: System, rng: np.random.Generator, k: int, pool=None,
                         helpers: int = 0, shared=None):
    """k samples, whether a funnel holds each, and whether the tree's policy takes the held ones
    to the goal (:func:`_reach`); ``helpers`` idle workers of ``pool`` roll out a share of them
    (``shared``: the tree as a :class:`lqrtree.parallel.Shared`)."""
    X = np.stack([sys.sample_states(sys.sample_region, rng) for _ in range(k)])
    held = np.array([tree.contains(x) for x in X], dtype=bool)
    reached = np.zeros(k, dtype=bool)
    if held.any():
        parts = np.array_split(X[held], helpers + 1) if helpers > 0 and held.sum() >= 8 else [X[held]]
        handles = [pool.submit(_reach, shared, P) for P in parts[1:]]
        out = [_reach(tree, parts[0])]
        for h in handles:
            pool.wait(h)
            out.append(pool.result(h))
        reached[held] = np.concatenate(out)
    return list(zip(X, held, reached))


def _finish(rep: BuildReport, t_start: float) -> None:
    rep.wall_time_s = time.perf_counter() - t_start
    tb = rep.time_breakdown_s
    tb["other"] = max(0.0, rep.wall_time_s - tb["trajopt"] - tb["tvlqr"] - tb["verify"])
