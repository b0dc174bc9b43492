"""One extension of the tree (the paper's Alg. 2, inner step): connect a sample to the nearest row
by collocation, stabilise by TVLQR with the parent's funnel as final cost, verify; a pure function
of (snapshot, sample, seed), so that several run at once in worker processes.  Walkers' extensions
are :mod:`lqrtree.planner.hybrid`'s."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..control import GridSolution, tvlqr
from ..goal.certify import make_goal
from ..integrate import rk4_step
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from ..trajectory import Segment, Trajectory
from ..trajopt import collocate
from ..tree import Tree
from .branch import certified_extension
from .hybrid import extend_hybrid
from .options import BuildOptions
from .report import Extension, Outcome
from .snapshot import Snapshot


def goal_tree(sys: System, opts: BuildOptions, rng: np.random.Generator) -> Tree:
    """A tree holding only the goal (:func:`lqrtree.goal.certify.make_goal`)."""
    return Tree(sys, goal=make_goal(sys, opts.verifier, opts.verifier_options, opts.funnels, rng,
                                        opts.walker.fitted))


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


def extend(sys: System, snap: Snapshot, x_s: np.ndarray, seed, opts: BuildOptions,
           stop: StopCondition = NEVER) -> Extension:
    """Try to connect sample ``x_s`` to the tree of the snapshot ``snap``.

    Returns the new branch (TVLQR grid and verified rho) ending at the nearest row, or the
    reason it failed.  Never raises for planning failures.  Every solve ends once ``stop``
    holds (the result is then a failure, which the build discards).
    """
    if snap.links is not None:
        return extend_hybrid(sys, snap, x_s, seed, opts, stop)
    x0, S, rho, rows = snap.x0, snap.form, snap.rho, snap.rows
    rng = np.random.default_rng(seed)
    tm = {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0}
    j = snap.nearest(sys, x_s)
    target = x0[j]
    start = target + sys.wrap(x_s - target)
    t = time.perf_counter()
    res = collocate(sys, start, target, options=opts.collocation, rng=rng, stop=stop)
    if not res.success and opts.collocation.alternative_windings:
        for alt in alternative_starts(sys, start, target):
            if stop():
                break
            res = collocate(sys, alt, target, options=opts.collocation, rng=rng, stop=stop)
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
    return certified_extension(sys, sols[:1], rho_end, opts, rng, stop, int(rows[j]), tm)


@dataclass(frozen=True)
class ExtensionContext:
    """What every extension task of one tree version shares, sent to each worker once
    (:class:`lqrtree.parallel.Shared`)."""

    system: System
    snapshot: Snapshot
    options: BuildOptions
    stop: StopCondition = NEVER


def run_extension(ctx: ExtensionContext, x_s: np.ndarray, seed) -> Extension:
    """One extension task (what a worker runs): :func:`extend` in ``ctx``."""
    return extend(ctx.system, ctx.snapshot, x_s, seed, ctx.options, ctx.stop)
