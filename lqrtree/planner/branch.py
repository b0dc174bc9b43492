"""A branch's funnel by the build's verifier: Lyapunov levels (``sampling``, ``sos``), or, for the
``simulation`` verifier, a large level falsified later by the tree's samples (fixed points) or
levels by rollouts to the goal (walkers with ``WalkerOptions.rollouts == "goal"``)."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..funnels.verifiers import get_verifier
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .options import BranchFunnel, BuildOptions, WalkerRollouts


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
    # not on walkers: large fresh funnels around a gait take every state off it (docs/walker.md)
    return get_verifier(opts.verifier).falsifies_by_tree and opts.tree_falsification and not sys.hybrid


def to_goal(sys: System, opts: BuildOptions) -> bool:
    # walkers' branches certified by rollouts to the goal (lqrtree.funnels.rollout, .fitted)
    w = opts.walker
    return bool(sys.hybrid) and get_verifier(opts.verifier).falsifies_by_tree and (
        w.rollouts == WalkerRollouts.GOAL or w.branch_funnel == BranchFunnel.FITTED)
