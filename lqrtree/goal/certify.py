"""Each goal made and certified: a fixed point's LQR with its region of attraction by the build's
verifier (:func:`fixed_point_goal`), a walker's gait with Alg. 1's controller, its certified core
and its basin, indexed by the cycle's clock (:func:`goal_cycle`) or by phase
(:func:`transverse_goal`); :func:`make_goal` picks by the system and the build's options."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution, lqr
from ..closedloop.chain import Chain
from ..funnels.basin import basin_shape, cycle_basin
from ..funnels.fitted import fitted_basin
from ..funnels.poincare import post_impact_set
from ..funnels.options import VerifierOptions
from ..funnels.return_map import cycle_funnel
from ..funnels.transverse import gait_funnel, goal_rows, transverse_basin
from ..funnels.verifiers import get_verifier
from ..systems.base import System
from .base import FixedPointGoal, Goal
from .cycle import CycleGoal
from .gait import GaitOptions, find_limit_cycle
from .riccati import cycle_shape, periodic_tvlqr
from .sections import SectionGoal
from .transverse import TransverseGoal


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


def section_goal(sys: System, gait: GaitOptions | None = None, verifier_options: VerifierOptions | None = None,
                 seed: int = 0, verifier: str | None = None, within: int = 2) -> SectionGoal:
    """The time-indexed goal (:func:`goal_cycle`) with its post-impact set E_0 certified
    (:func:`lqrtree.funnels.poincare.post_impact_set`) as its certified set, and E_0's preimage
    within ``within`` strikes as its funnel (:mod:`lqrtree.goal.sections`)."""
    base = goal_cycle(sys, gait, verifier_options, seed, verifier)
    E0 = post_impact_set(Chain(sys, base.pieces()), seed=seed)
    info = dict(base.info, sections=E0.report, funnels="sections", within=within)
    return SectionGoal(sys, base.funnel, base.rho, E0.level_set, E0.section.D, E0.section.W, within, info,
                       base.cycle)


def fitted_goal(sys: System, gait: GaitOptions | None = None, verifier_options: VerifierOptions | None = None,
                seed: int = 0, verifier: str | None = None) -> CycleGoal:
    """The time-indexed goal (:func:`goal_cycle`) with its basin fitted per block of the gait's
    rows to the gait controller's rollouts (:func:`lqrtree.funnels.fitted.fitted_basin`): the
    set branches end in and the tree claims near the gait, far thicker than the basin's
    region-scaled ball."""
    base = goal_cycle(sys, gait, verifier_options, seed, verifier)
    form, rho, finfo = fitted_basin(sys, base, np.random.default_rng([seed, 23]))
    info = dict(base.info, funnels="fitted", fitted_basin=finfo)
    return CycleGoal(base.funnel, rho, base.core, info, cycle=base.cycle, form=form)


def transverse_goal(sys: System, gait: GaitOptions | None = None, seed: int = 0) -> TransverseGoal:
    """The phase-indexed goal (:mod:`lqrtree.funnels.transverse`): the gait, its transverse law and
    certified funnel (the core, where success is judged), the transverse basin certified by
    rollouts into it, and its rows as branches see them (:func:`~lqrtree.funnels.transverse.goal_rows`)."""
    gait = gait or GaitOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, rinfo = periodic_tvlqr(sys, cycle, gait)
    rng = np.random.default_rng([seed, 17])
    core = gait_funnel(sys, sol, rng)
    basin = transverse_basin(sys, core, rng)
    fr = core.frame
    S, Sdot, K, rho = goal_rows(sys, basin, rng)
    rows = GridSolution(fr.t, fr.x0, fr.u0, fr.xd0, S, Sdot, K)
    info = {"riccati": rinfo, "funnel": core.info, "basin": basin.info, "funnels": "transverse",
            **cycle.summary(), "period_s": fr.period}
    return TransverseGoal(rows, rho, basin, info, cycle=cycle)


def make_goal(sys: System, verifier: str, options: VerifierOptions, goal_funnel: str,
              rng: np.random.Generator) -> Goal:
    """The goal a build of ``sys`` grows from: a fixed point's, or (limit cycles) the gait's, by
    its clock (``goal_funnel="time"``; ``"fitted"``: its basin fitted to rollouts), certified on
    its post-impact section (``"sections"``) or by phase (``"transverse"``)."""
    if sys.x_goal is not None:
        return fixed_point_goal(sys, verifier, options, rng)
    seed = int(rng.integers(2**31))
    if goal_funnel == "transverse":
        return transverse_goal(sys, seed=seed)
    if goal_funnel == "sections":
        return section_goal(sys, verifier_options=options, seed=seed, verifier=verifier)
    if goal_funnel == "fitted":
        return fitted_goal(sys, verifier_options=options, seed=seed, verifier=verifier)
    return goal_cycle(sys, verifier_options=options, seed=seed, verifier=verifier)
