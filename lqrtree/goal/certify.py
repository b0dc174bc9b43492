"""Each goal made and certified: a fixed point's LQR with its region of attraction by the build's
verifier (:func:`fixed_point_goal`), a walker's gait with Alg. 1's controller, its certified core
and its basin by the cycle's clock (:func:`goal_cycle`; :func:`fitted_goal`: the basin fitted to
the gait controller's rollouts); :func:`make_goal` picks by the system and the build's funnels."""
from __future__ import annotations

import numpy as np

from ..control import lqr
from ..funnels.basin import basin_shape, cycle_basin
from ..funnels.fitted import fitted_basin
from ..funnels.options import FittedOptions, VerifierOptions
from ..funnels.verifiers import core_certificate, goal_certificate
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
    return FixedPointGoal(xg, ug, S, K, goal_certificate(verifier, sys, xg, ug, S, K, options, rng).level)


def goal_cycle(sys: System, gait: GaitOptions | None = None, verifier_options: VerifierOptions | None = None,
               seed: int = 0, verifier: str | None = None) -> CycleGoal:
    """Everything the tree needs of its goal: the gait, its controller (Alg. 1), its certified
    core (:func:`~lqrtree.funnels.verifiers.core_certificate`: the return map sampled, with
    ``verifier="sos"`` also its SoS level, the core's level the smaller of the two) and its basin
    (:func:`~lqrtree.funnels.basin.cycle_basin`); their certificates' records are the goal's
    ``info["funnel"]`` and ``info["basin"]``."""
    gait = gait or GaitOptions()
    vo = verifier_options or VerifierOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, info = periodic_tvlqr(sys, cycle, gait)
    shaped = cycle_shape(sys, sol, jump="resync")
    rng = np.random.default_rng([seed, 17])
    core = core_certificate(verifier or "sampling", sys, sol, shaped, vo, rng)
    basin = basin_shape(sys, sol)
    cert = cycle_basin(sys, basin, (shaped.S, core.level), rng)
    return CycleGoal(basin, cert.rhos[0], (shaped.S, core.level), {"riccati": info, "funnel": core.record(),
                     "basin": cert.record(), **cycle.summary()}, cycle=cycle)


def fitted_goal(sys: System, gait: GaitOptions | None = None, verifier_options: VerifierOptions | None = None,
                seed: int = 0, verifier: str | None = None, fitted: FittedOptions | None = None) -> CycleGoal:
    """The time-indexed goal (:func:`goal_cycle`) with its basin fitted per block of the gait's
    rows to the gait controller's rollouts (:func:`lqrtree.funnels.fitted.fitted_basin`): the
    set branches end in and the tree claims near the gait, far thicker than the basin's
    region-scaled ball."""
    base = goal_cycle(sys, gait, verifier_options, seed, verifier)
    cert = fitted_basin(sys, base, np.random.default_rng([seed, 23]), fitted)
    info = dict(base.info, funnels="fitted", fitted_basin=cert.record())
    return CycleGoal(base.funnel, cert.rhos[0], base.core, info, cycle=base.cycle, form=cert.forms[0])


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
