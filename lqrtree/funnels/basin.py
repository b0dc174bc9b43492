"""The cycle's basin: the goal funnel branches end in, a region-scaled form whose levels phase by
phase are certified by rollouts that walk into the core."""
from __future__ import annotations

import numpy as np

from ..closedloop.chain import Chain
from ..closedloop.simulation import run_periods
from ..closedloop.tracking import Tracker
from ..control import GridSolution
from ..goal.cycle import CycleGoal
from ..systems.base import System
from .certificate import Certificate, Stats
from .geometry import boundary_points, ellipsoid_samples, region_scale, unit_directions


def basin_shape(sys: System, sol: GridSolution) -> GridSolution:
    """The basin's quadratic form: the same at every phase, each coordinate scaled by the
    sampling region's margin around the gait (``sys.REGION_MARGIN``), so that level c holds the
    states within sqrt(c) margins of the gait.  The core's noise-shaped form is a needle in the
    directions that the hip torque cannot reach in one step; this one holds far more of the
    states near the gait at a level whose states all reach the core (docs/walker.md)."""
    G, n = len(sol.t), sys.n
    margin = region_scale(sys)
    S = np.broadcast_to(np.diag(1.0 / margin ** 2), (G, n, n)).copy()
    return GridSolution(sol.t, sol.x0, sol.u0, sol.xd0, S, np.zeros_like(S), sol.K)


def basin_trials(sys: System, basin: GridSolution, levels: np.ndarray, core: tuple[np.ndarray, float],
                 rng: np.random.Generator, periods: int = 10, stride: int = 6, per_start: int = 24,
                 uniform_levels: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States of {V_basin <= levels[k]} at every ``stride``-th grid time k (2/3 on the boundary,
    1/3 inside; or, with ``uniform_levels``, each on the boundary of a level drawn uniformly in
    (0, levels[k]]) run under the cycle's controller for ``periods`` periods.  Returns (start grid
    index, V at the start, success): no fall, and inside the core at the end of a period after
    the first, with a strike in that period."""
    G, n = len(basin.t), sys.n
    T = basin.t[-1] - basin.t[0]
    X, k0 = [], []
    for k in range(0, G - 1, stride):
        c = levels[k]
        if uniform_levels:
            lv = c * rng.uniform(0.0, 1.0, per_start)
            dirs = unit_directions(n, per_start, rng)[2 * n:]
            pts = np.sqrt(lv)[:, None] * boundary_points(basin.S[k], 1.0, dirs)
        else:
            nb = per_start * 2 // 3
            pts = np.concatenate([boundary_points(basin.S[k], c, unit_directions(n, nb, rng)[2 * n:]),
                                  ellipsoid_samples(basin.S[k], c, per_start - nb, rng)])
        X.append(basin.x0[k] + pts)
        k0.append(np.full(len(pts), k))
    X, k0 = np.concatenate(X), np.concatenate(k0)
    keep = sys.admissible(X)
    X, k0 = X[keep], k0[keep]
    # one goal runs the loops (its basin funnel) and judges them (its core)
    judge = CycleGoal(basin, levels, core)
    pol = Tracker(Chain(sys, judge.pieces(), judge))
    pol.reset(len(X))
    pol.start_at(k0)
    d = sys.wrap(X - basin.x0[k0])
    V0 = np.einsum("bi,bij,bj->b", d, basin.S[k0], d)
    # period by period; a state that has struck and is inside the core at the end of a period is
    # done (the core maps into itself: :func:`cycle_funnel`), one that fell has failed
    ok = run_periods(sys, pol, X, T, periods, lambda roll, j: judge.success(sys, roll, min_steps=1) if j > 0
                     else np.zeros(len(roll.x), dtype=bool))
    return k0, V0, ok


def cycle_basin(sys: System, basin: GridSolution, core: tuple[np.ndarray, float],
                rng: np.random.Generator, c_max: float = 0.02, periods: int = 10, stride: int = 6,
                max_rounds: int = 16, shrink: float = 0.8) -> Certificate:
    """The basin's certificate, its level rho(t) phase by phase: one round of states at levels
    spread over (0, c_max] at every ``stride``-th grid time, each such time's level set just below its
    smallest failing state, then rounds on the boundary and inside until two in a row have no
    failure (a failure lowers its phase's level below it).  Between the tested times rho is the
    smaller of its two neighbours'.  Falsification by rollouts (Reist & Tedrake's idea, for the
    goal), not a proof: ``lqrtree evaluate`` measures what it buys.  Phase by phase because the
    walker's margin differs along the step: right after the strike a stance-rate deficit of 4 %
    of the region's margin stalls it over the stance foot."""
    G = len(basin.t)
    tested = np.arange(0, G - 1, stride)
    level = np.full(G, c_max)

    def lower(k0, V0, ok):
        for k in np.unique(k0[~ok]):
            level[k] = min(level[k], shrink * float(V0[(k0 == k) & ~ok].min()))

    def spread(lv):
        """rho on the whole grid: each tested time's level, the smaller neighbour's in between."""
        vals = lv[tested]
        nxt = np.append(vals[1:], vals[0])          # the step is periodic
        idx = np.minimum(np.arange(G) // stride, len(tested) - 1)
        out = np.minimum(vals[idx], nxt[idx])
        out[tested] = vals
        return out

    k0, V0, ok = basin_trials(sys, basin, spread(level), core, rng, periods, stride, uniform_levels=True)
    lower(k0, V0, ok)
    rounds = [(len(ok), int((~ok).sum()))]
    clean = 0
    while clean < 2 and len(rounds) < max_rounds:
        k0, V0, ok = basin_trials(sys, basin, spread(level), core, rng, periods, stride)
        rounds.append((len(ok), int((~ok).sum())))
        if ok.all():
            clean += 1
        else:
            clean = 0
            lower(k0, V0, ok)
    rho = spread(level)
    if clean < 2:
        raise RuntimeError(f"the cycle's basin did not settle in {max_rounds} rounds "
                           f"(levels {rho.min():.3g} to {rho.max():.3g}; {rounds})")
    states, failed = np.sum(rounds, axis=0)
    return Certificate("rollouts into the core", [rho], stats=Stats(int(states), int(failed), len(rounds)),
                       periods=periods)
