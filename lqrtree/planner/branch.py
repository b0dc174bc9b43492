"""A branch's funnel by the build's verifier: Lyapunov levels (``sampling``, ``sos``), or, for the
``simulation`` verifier, a large level falsified later by the tree's samples (fixed points),
levels falsified by rollouts into the parent's slice (walkers, ``funnels="riccati"``), or forms
fitted to the branch's rollouts (walkers, ``funnels="fitted"``: :mod:`lqrtree.funnels.fitted`)."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..funnels.verifiers import get_verifier
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .options import BuildOptions, Funnels


def verify_branch(sys: System, sol: GridSolution, rho_final: float, opts: BuildOptions,
                  rng: np.random.Generator, stop: StopCondition = NEVER) -> np.ndarray:
    """rho on one branch's grid by the build's verifier (:func:`lqrtree.funnels.verifiers.get_verifier`)."""
    if falsifies(sys, opts):
        # falsified later by the samples it holds (see BuildOptions.tree_falsification)
        rho = np.full(len(sol.t), opts.verifier_options.sim_rho_init)
        rho[-1] = rho_final
        return rho
    return get_verifier(opts.verifier).branch(sys, sol, rho_final, opts.verifier_options, rng, stop)


def falsifies(sys: System, opts: BuildOptions) -> bool:
    # not on walkers: large fresh funnels around a gait take every state off it
    # (docs/experiments/retired.md)
    return get_verifier(opts.verifier).falsifies_by_tree and opts.tree_falsification and not sys.hybrid


def to_goal(sys: System, opts: BuildOptions) -> bool:
    # walkers' branches fitted to their rollouts and certified by rollouts to the goal
    return bool(sys.hybrid) and opts.funnels == Funnels.FITTED


def certificate(sys: System, opts: BuildOptions) -> str:
    """The words of the certificate a branch of ``sys`` gets under ``opts`` (report.json's
    ``certificate``): every accepted combination of verifier and funnels names its own."""
    if to_goal(sys, opts):
        return "fitted forms certified by rollouts into the goal's certified sets"
    if falsifies(sys, opts):
        return "levels falsified by the tree's rollouts (Reist & Tedrake)"
    if opts.verifier == "simulation":
        return "levels falsified by rollouts into the parent's funnel slice"
    if opts.verifier == "sos":
        return "sums of squares at sampled times" + (" (the strike by rollouts and SoS)" if sys.hybrid else "")
    return "Lyapunov conditions at sampled boundary points" + (" (the strike by rollouts)" if sys.hybrid else "")
