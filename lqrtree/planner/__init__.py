"""Growing the tree (the paper's Alg. 2), in parts: the options (:mod:`.options`), what an extension
takes of the tree (:mod:`.snapshot`), one extension for fixed points (:mod:`.extend`) and for
walkers (:mod:`.hybrid`), a branch's certificate by the build's verifier (:mod:`.branch`), the
build under way (:mod:`.run`) with its sampler and coverage check (:mod:`.sampler`) and the loop itself (:mod:`.loop`: :func:`build`), with its report
and checkpoint state (:mod:`.report`)."""
from .branch import certify_branch
from .extend import alternative_starts, consistent_nominal, extend, goal_tree
from .hybrid import advance, tree_guess
from .loop import build
from .options import BuildOptions, Funnels, WalkerOptions, build_options, default_funnels, window
from .report import BuildReport, BuildState, Extension, Outcome
from .sampler import Coverage, Sampler, falsification_block
from .snapshot import Snapshot, TreeLinks, snapshot

__all__ = ["BuildOptions", "BuildReport", "BuildState", "Coverage", "Extension", "Funnels", "Outcome", "Sampler",
           "Snapshot", "TreeLinks", "WalkerOptions", "advance", "alternative_starts",
           "build", "build_options", "certify_branch", "consistent_nominal", "default_funnels", "extend",
           "falsification_block", "goal_tree",
           "snapshot", "tree_guess", "window"]
