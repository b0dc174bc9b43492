"""The LQR-tree: a chain of funnelled pieces (:mod:`lqrtree.closedloop.chain`) pointing, piece by
piece, at its goal (:mod:`lqrtree.goal`), with what a user asks of it: which funnels hold a state,
its policy, its goal's trajectory, and its file (:mod:`lqrtree.treefile`).

Node 0 is the goal; every other node is a branch added by the planner, ending in a row of an
older node.  A tree whose branch funnels were falsified rather than certified (Reist & Tedrake's
``simulation`` verifier) looks holding funnels up by their cost-to-go (``by_cost``) and claims
nothing outside its sampling region; one whose walker branches were certified by rollouts to the
goal keeps a loop on the branch it entered (``commit``).
"""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np

from . import treefile
from .closedloop.chain import Chain, Piece
from .goal import CycleGoal, FixedPointGoal, Goal
from .systems import System, get_system
from .treefile import TreeFileError

__all__ = ["Tree", "TreeFileError", "load"]

#: the metadata values a tree file marks its look-up rule and its branches' certificate with
_BY_COST = ("lookup", "cost_to_go")
_COMMIT = ("branch_funnels", "rollouts to the goal")


class Tree(Chain):
    """``Tree(system, goal=goal)``: a tree holding only its goal; ``pieces`` (goal's first) when
    the tree is read back or copied.  ``meta``: JSON-able facts (build options, report)."""

    def __init__(self, system: System, pieces: list[Piece] | None = None, meta: dict | None = None,
                 goal: Goal | None = None):
        if pieces is None and goal is not None:
            pieces = goal.pieces()
        super().__init__(system, pieces, goal)
        self.meta = dict(meta or {})

    def copy(self) -> "Tree":
        """A tree to grow or falsify on its own: fresh funnel levels and metadata; the nominals and
        gains (never changed once made) and the goal are shared."""
        t = Tree(self.system, [replace(p, rho=p.rho.copy()) for p in self.pieces], dict(self.meta), self.goal)
        t.by_cost, t.commit = self.by_cost, self.commit
        return t

    def first(self, pieces: int) -> "Tree":
        """The tree as it stood when it had only its first ``pieces`` pieces (sharing them)."""
        t = Tree(self.system, self.pieces[:pieces], self.meta, self.goal)
        t.by_cost, t.commit = self.by_cost, self.commit
        return t

    # ---- queries ----------------------------------------------------------------------------
    def exclude(self, x: np.ndarray, factor: float = 0.99) -> int:
        """Shrink every branch's funnel slice that holds x to ``factor`` times V there, so that
        none holds it any more (falsification by a failed rollout); returns how many shrank.
        The goal's funnel keeps its own certificate: success is judged by it."""
        fl = self.flat()
        rows = self.containing(x)
        rows = rows[[self.pieces[p].node != 0 for p in fl.piece[rows]]] if len(rows) else rows
        V = self.values(x, rows)
        for r, v in zip(rows, V):
            self.pieces[fl.piece[r]].rho[fl.index[r]] = factor * v
        self.changed()
        return len(rows)

    def contains(self, x: np.ndarray) -> bool:
        """True when x lies in a verified funnel (at some time of some branch).  Funnels falsified
        by the tree's rollouts (simulation verifier) were tested only at states of the sampling
        region, so outside it they claim nothing.  A state that cannot physically occur (a
        walker's swing foot below the ground in front) is in no funnel: the ellipsoids of a
        pre-impact piece reach across the guard, but the mode's dynamics end there."""
        x = np.asarray(x, float)
        if not self.system.admissible(x):
            return False
        if self.by_cost and not self.system.sample_region.contains(self.system.wrap(x)):
            return False
        return len(self.containing(x)) > 0

    def nearest(self, x: np.ndarray) -> int:
        """Flat row minimising the TVLQR cost-to-go metric V(x, t) over rows with a funnel."""
        fl = self.flat()
        v = self.values(x)
        v[fl.rho <= 0] = np.inf
        return int(np.argmin(v))

    def controller(self, root_only: bool = False, entry: bool | None = None):
        """The tree's policy ``ctrl(t, x)`` (``root_only``: the goal's controller alone;
        ``entry``: states in no funnel choose theirs by simulation, :mod:`lqrtree.policy.entry`;
        None: the system's default, ``System.outside_fallback == "simulation"``)."""
        from .policy import TreeController       # the policy is built on the tree: one layer up
        return TreeController(self, root_only=root_only, entry=entry)

    def goal_trajectory(self):
        """(t_k, x_k, u_k): the fixed point (one sample) or the limit cycle over one period."""
        goal = [p for p in self.pieces if p.node == 0]
        if goal[0].stationary:
            s = goal[0].sol
            return s.t[:1].copy(), s.x0[:1].copy(), s.u0[:1].copy()
        t = np.concatenate([p.sol.t for p in goal])
        return t, np.concatenate([p.sol.x0 for p in goal]), np.concatenate([p.sol.u0 for p in goal])

    # ---- files ------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write plain arrays plus JSON metadata, atomically (:mod:`lqrtree.treefile`).  The
        metadata names the system and holds its constructor parameters (:meth:`System.params`):
        :func:`load` rebuilds the model the funnels were verified on, not the defaults."""
        path = os.fspath(path)
        if os.path.isdir(path):
            path = os.path.join(path, "tree.npz")
        meta = dict(self.meta, system=self.system.name, system_params=self.system.params())
        extra = {}
        if self.goal is not None:
            if self.goal.info:
                meta["goal"] = self.goal.info
            meta.update(self.goal.meta())
            extra = self.goal.arrays()
        for on, (key, value) in ((self.by_cost, _BY_COST), (self.commit, _COMMIT)):
            if on:
                meta[key] = value
        treefile.write(path, self.pieces, self.flat(), meta, extra)


def load(path: str | os.PathLike) -> Tree:
    """Load a tree file (or a directory holding tree.npz); never executes code from it.  Every
    array and metadata entry the tree uses is checked (:mod:`lqrtree.treefile`), so a file from
    elsewhere either loads into a tree whose policy and queries work or fails here with one
    :class:`TreeFileError` naming the file."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "tree.npz")
    data, meta = treefile.read(path)
    try:
        system = _system(meta)
        pieces = treefile.pieces_of(data, system)
        goal = _goal(data, meta, pieces, system)
    except KeyError as exc:
        raise TreeFileError(f"{path}: missing entry {exc}") from None
    except ValueError as exc:            # TreeFileError included: name the file
        raise TreeFileError(f"{path}: {exc}") from None
    flags = {_BY_COST[0]: meta.get(_BY_COST[0]) == _BY_COST[1], _COMMIT[0]: meta.get(_COMMIT[0]) == _COMMIT[1]}
    drop = ("format", "format_version", "goal", "goal_core_level", *flags)
    tree = Tree(system, pieces, {k: v for k, v in meta.items() if k not in drop}, goal)
    tree.by_cost, tree.commit = flags[_BY_COST[0]], flags[_COMMIT[0]]
    if not tree.horizon() <= treefile.MAX_SECONDS:     # tgo along the links, the goal's settling
        raise TreeFileError(f"{path}: its loops would take {tree.horizon():.3g} s to reach the goal and "
                            f"settle; no tree takes over {treefile.MAX_SECONDS:g} s")
    return tree


def _goal(data: dict, meta: dict, pieces: list[Piece], system: System) -> Goal:
    """The goal the file's first piece stands for, with what the file stores beside it (its
    arrays checked as the pieces' are: the core's form definite)."""
    info = meta.get("goal", {})
    first = pieces[0]
    if first.stationary:
        return FixedPointGoal.of_piece(first, info)
    G = len(first.sol.t)
    if "tv_t" in data or "sec_Q" in data:
        raise TreeFileError("its goal is a phase-indexed or section goal, retired at lqrtree fbf3f5f "
                            "(docs/experiments/retired.md); rebuild the tree")
    core = None
    if "goal_core_S" in data:
        if "goal_core_level" not in meta:
            raise TreeFileError("the goal's core has no level (metadata 'goal_core_level')")
        cS = treefile.floats(data, "goal_core_S", (G, system.n, system.n))
        treefile.check_forms(cS, "the goal's core form 'goal_core_S'")
        core = (cS, float(meta["goal_core_level"]))
    return CycleGoal(first.sol, first.rho, core, info, form=first.form)


def _system(meta: dict) -> System:
    """The model the tree was built on: its registry name with the stored parameters (files
    written before parameters were stored hold the defaults)."""
    name, params = meta["system"], meta.get("system_params", {})
    try:
        return get_system(name, **params)
    except (TypeError, ValueError, KeyError) as exc:
        raise TreeFileError(f"system {name!r} cannot be rebuilt: {exc}") from None
