"""Each goal made and certified: a fixed point's LQR with its region of attraction by the build's
verifier (:func:`fixed_point_goal`), a walker's gait with Alg. 1's controller, its certified core
and its basin by the cycle's clock (:func:`goal_cycle`; :func:`fitted_goal`: the basin fitted to
the gait controller's rollouts); :func:`make_goal` picks by the system and the build's funnels."""
from __future__ import annotations

import numpy as np

from ..control import lqr
from ..funnels.basin import basin_shape, cycle_basin
from ..funnels.fitted import FittedOptions, fitted_basin
from ..funnels.options import VerifierOptions
from ..funnels.return_map import cycle_funnel
from ..funnels.verifiers import get_verifier
from ..systems.base import System
from .base import FixedPointGoal, Goal
from .cycle import CycleGoal
from .gait import GaitOptions, find_limit_cycle
from .riccati import cycle_shape, periodic_tvlqr


def fixed_point_goal(sys: System, verifier: str, options: VerifierOptions,
                     rng: np.random.Generator) -> FixedPointGoal:
    """The LQR at the fixed point and its region of attraction's level by ``verifier``."""
    xg, ug = sys.x_goal, sys.u_goal
    K, S = lqr(sys, xg, ug)
    rho = get_verifier(verifier).goal(sys, xg, ug, S, K, options, rng)
    return FixedPointGoal(xg, ug, S, K, rho)


def goal_cycle(sys: System, gait: GaitOptions | None = None, verifier_options: VerifierOptions | None = None,
               seed: int = 0, verifier: str | None = None) -> CycleGoal:
    """Everything the tree needs of its goal: the gait, its controller (Alg. 1), its certified
    core (:func:`~lqrtree.funnels.return_map.cycle_funnel`, then the verifier's own
    :meth:`~lqrtree.funnels.verifiers.Verifier.cycle_core`: with ``verifier="sos"`` also the return
    map's SoS level, the core's level the smaller of the two) and its basin
    (:func:`~lqrtree.funnels.basin.cycle_basin`)."""
    gait = gait or GaitOptions()
    vo = verifier_options or VerifierOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, info = periodic_tvlqr(sys, cycle, gait)
    shaped = cycle_shape(sys, sol, jump="resync")
    rng = np.random.default_rng([seed, 17])
    rho_core, finfo = cycle_funnel(sys, shaped, vo, rng)
    level = float(rho_core[0])
    level, finfo = get_verifier(verifier or "sampling").cycle_core(sys, sol, shaped.S[0], level, vo, finfo)
    core = (shaped.S, level)
    basin = basin_shape(sys, sol)
    rho, binfo = cycle_basin(sys, basin, core, rng)
    return CycleGoal(basin, rho, core, {"riccati": info, "funnel": finfo, "basin": binfo, **cycle.summary()},
                     cycle=cycle)


def fitted_goal(sys: System, gait: GaitOptions | None = None, verifier_options: VerifierOptions | None = None,
                seed: int = 0, verifier: str | None = None, fitted: FittedOptions | None = None) -> CycleGoal:
    """The time-indexed goal (:func:`goal_cycle`) with its basin fitted per block of the gait's
    rows to the gait controller's rollouts (:func:`lqrtree.funnels.fitted.fitted_basin`): the
    set branches end in and the tree claims near the gait, far thicker than the basin's
    region-scaled ball."""
    base = goal_cycle(sys, gait, verifier_options, seed, verifier)
    form, rho, finfo = fitted_basin(sys, base, np.random.default_rng([seed, 23]), fitted)
    info = dict(base.info, funnels="fitted", fitted_basin=finfo)
    return CycleGoal(base.funnel, rho, base.core, info, cycle=base.cycle, form=form)


def make_goal(sys: System, verifier: str, options: VerifierOptions, funnels: str,
              rng: np.random.Generator, fitted: FittedOptions | None = None) -> Goal:
    """The goal a build of ``sys`` grows from: a fixed point's, or (limit cycles) the gait's by
    its clock, with its basin fitted to the gait controller's rollouts (``funnels="fitted"``) or
    the region-scaled ball certified by rollouts (``"riccati"``, the paper's)."""
    if sys.x_goal is not None:
        return fixed_point_goal(sys, verifier, options, rng)
    seed = int(rng.integers(2**31))
    if funnels == "fitted":
        return fitted_goal(sys, verifier_options=options, seed=seed, verifier=verifier, fitted=fitted)
    return goal_cycle(sys, verifier_options=options, seed=seed, verifier=verifier)
