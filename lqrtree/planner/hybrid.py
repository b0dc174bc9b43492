"""A walker's extension: the nearest row by V/rho, a target a lead ahead of it along the tree, hybrid
collocation through the heel strikes on the way with the tree's own motion as the first guess,
TVLQR with the jump, and the funnels verified backwards through each strike."""
from __future__ import annotations

import time

import numpy as np

from ..control import tvlqr
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from ..trajectory import Segment, Trajectory
from ..trajopt import collocate
from .branch import certified_extension
from .options import BuildOptions
from .report import Extension, Outcome
from .snapshot import Snapshot, TreeLinks


def advance(links: TreeLinks, row: int, lead: float, max_impacts: int = 1):
    """Follow the tree from flat row ``row`` for ``lead`` seconds: (target row, the rows passed —
    one list of (first, last) row ranges per mode —, impacts crossed), stopping early rather than
    crossing one impact more than ``max_impacts``.  A branch's end hands over to its parent's
    row and the walk goes on there (stopping at a branch's end made every sample nearest to it
    try that one point only, which nearly always failed)."""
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


def plan_hybrid(sys: System, links, j: int, x_s, rng, opts: BuildOptions, stop: StopCondition):
    """Collocation from ``x_s`` to the tree ahead of flat row ``j`` (through at most one strike):
    the first of ``opts.walker.leads_s`` whose solve succeeds.  Returns (result or None, target
    row)."""
    tried, res, target = set(), None, -1
    for lead in opts.walker.leads_s:
        target, path, impacts = advance(links, j, lead)
        if target in tried or links.rho[target] <= 0:
            continue                     # the tree ends before this lead, or outside its funnels
        tried.add(target)
        guess = tree_guess(sys, links, path, x_s)
        res = collocate(sys, x_s, links.x0[target], impacts=impacts, options=opts.collocation,
                        rng=rng, guess=guess, stop=stop)
        if res.success or stop():
            break
    return res, target


def extend_hybrid(sys: System, snap: Snapshot, x_s, seed, opts: BuildOptions,
                  stop: StopCondition = NEVER) -> Extension:
    """A walker's extension: nearest row by V / rho, a target ``opts.walker.leads_s`` ahead of it
    along the tree (the first lead whose collocation succeeds), hybrid collocation through the
    impact on the way (impact times free), the tree's motion as the first guess, TVLQR with the
    jump, and the funnels by the build's certifier (:func:`lqrtree.planner.branch.certified_extension`):
    fitted to the branch's rollouts (``funnels="fitted"``) or the verifier's levels on the TVLQR's
    S, backwards through the impact (:func:`lqrtree.funnels.hybrid.through_strikes`)."""
    links = snap.links
    rng = np.random.default_rng(seed)
    tm = {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0}
    j = int(snap.rows[snap.nearest(sys, x_s, per_level=True)])
    t = time.perf_counter()
    res, target = plan_hybrid(sys, links, j, x_s, rng, opts, stop)
    tm["trajopt"] = time.perf_counter() - t
    if res is None:
        return Extension(False, Outcome.OUTSIDE, timings=tm)
    if not res.success:
        return Extension(False, Outcome.COLLOCATION, timings=tm, detail=str(res.status))
    t = time.perf_counter()
    sols = tvlqr(sys, res.trajectory, links.cost[target], substeps=opts.substeps, jump=opts.jump)
    tm["tvlqr"] = time.perf_counter() - t
    return certified_extension(sys, sols, float(links.rho[target]), opts, rng, stop, target, tm, links.tree)
