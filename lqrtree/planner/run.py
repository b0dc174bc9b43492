"""A build under way (:class:`Run`): its tree, report, sampler and streak; the draws in flight
(:class:`Entry`), their skip tests, and the commits in draw order (:func:`lqrtree.planner.build`
describes the sequence they form)."""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..goal import Goal
from ..parallel import Shared
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from ..tree import Tree
from .branch import certificate, falsifies, to_goal
from .sampler import Coverage, Sampler
from .extend import ExtensionContext, goal_tree, run_extension
from .options import BuildOptions
from .report import BuildReport, BuildState, Extension, finish, report_from
from .snapshot import snapshot


@dataclass
class Entry:
    """The samples of one draw step: the covered ones drawn before the next sample to connect,
    then that sample (``x_s``; None when the step ended before one, see :func:`build`)."""

    before: tuple                #: (random state, falsification queue) before its first draw
    n_pieces: int                #: the tree's pieces when it was drawn (a resume draws it on those)
    bound: int                   #: the streak's bound when it was drawn
    covered: list = field(default_factory=list)   #: "inside" or "recovered" per covered sample
    x_s: np.ndarray | None = None
    seed: list | None = None
    falsified: bool = False      #: held by a funnel whose rollout missed the goal
    #: (piece, index, level before) of each funnel row its exclusion shrank
    undo: list = field(default_factory=list)
    handle: object = None        #: the executor's handle of its extension

    @property
    def samples(self) -> int:
        return len(self.covered) + (self.x_s is not None)


@dataclass
class Run:
    """A build under way: its tree, report, sampler (:class:`~lqrtree.planner.sampler.Sampler`:
    its random state and, with tree falsification, the drawn samples with their rollouts'
    verdicts not yet used) and the run of consecutive covered-or-failed samples (what
    :class:`BuildState` saves), its coverage check, and the entries drawn and not yet committed."""

    sys: System
    opts: BuildOptions
    tree: Tree
    rep: BuildReport
    sampler: Sampler
    streak: int
    t_start: float
    #: draws beyond the resumed checkpoint's last commit, to make again ([pieces, bound] each)
    replay: list = field(default_factory=list)
    stop: StopCondition = NEVER
    pool: object = None                  #: the build's executor (falsification blocks share it)

    def __post_init__(self):
        self.falsify = self.sampler.falsify
        self.coverage = Coverage(self.opts.skip_covered, self.opts.skip_recovered, self.rep.time_breakdown_s)
        self.pending = deque()           #: entries drawn, not committed, in draw order
        self.drawn = self.rep.samples    #: samples drawn, committed or not
        self.bound = self.streak         #: the streak if every uncommitted sample failed
        self.version = 0                 #: counts the tree's changes (the snapshot's key)
        self._snap = None                #: (version, the shared snapshot of the tree then)
        self._tree_snap = None           #: ((tree, version), the shared tree then)

    @classmethod
    def fresh(cls, sys: System, opts: BuildOptions, goal: Goal | None, t_start: float | None = None) -> "Run":
        t_start = time.perf_counter() if t_start is None else t_start
        rep = BuildReport(sys.name, opts.verifier, opts.seed, funnels=str(opts.funnels),
                          certificate=certificate(sys, opts), build_options=opts.to_json())
        tv = time.perf_counter()
        if goal is not None:
            tree = Tree(sys, goal=goal)
        else:
            tree = goal_tree(sys, opts, np.random.default_rng([opts.seed, 2**31]))
        rep.time_breakdown_s["verify"] += time.perf_counter() - tv
        return cls(sys, opts, tree, rep, _sampler(sys, opts, np.random.default_rng(opts.seed)), 0, t_start)

    @classmethod
    def resumed(cls, sys: System, opts: BuildOptions, tree: Tree, state: BuildState,
                t_start: float | None = None) -> "Run":
        rng = np.random.default_rng(opts.seed)
        rep = report_from(state.report)
        rng.bit_generator.state = state.rng_state
        queue = [(np.array(x, float), bool(h), bool(r)) for x, h, r in state.queue]
        t_start = time.perf_counter() if t_start is None else t_start
        return cls(sys, opts, tree.copy(), rep, _sampler(sys, opts, rng, queue), state.streak,
                   t_start - rep.wall_time_s, replay=[list(r) for r in state.replay])

    # ---- checkpoints --------------------------------------------------------------------------
    def committed_tree(self) -> Tree:
        """The tree without the effects of the entries not committed (their exclusions)."""
        undo = [u for e in self.pending for u in e.undo]
        if not undo:
            return self.tree
        tree = self.tree.copy()
        for piece, index, level in reversed(undo):
            tree.pieces[piece].rho[index] = level
        return tree

    def state(self) -> BuildState:
        rng_state, queue = self.pending[0].before if self.pending else self.sampler.state()
        return BuildState(rng_state, self.streak, self.rep.to_json(),
                          [[x.tolist(), bool(h), bool(r)] for x, h, r in queue],
                          [[e.n_pieces, e.bound] for e in self.pending])

    def save(self, checkpoint) -> None:
        finish(self.rep, self.t_start)
        self.tree.meta["build_report"] = self.rep.to_json()
        checkpoint(self.committed_tree(), self.rep, self.state())

    def discard(self) -> None:
        """Take back the entries not committed: the sampler's and the queue's state before them,
        their exclusions."""
        if not self.pending:
            return
        self.tree = self.committed_tree()
        self.sampler.restore(self.pending[0].before)
        self.pending.clear()
        self.drawn, self.bound = self.rep.samples, self.streak
        self.version += 1

    # ---- drawing ------------------------------------------------------------------------------
    def refill(self, tree: Tree) -> None:
        """The sampler's next falsification block, against ``tree``."""
        t = time.perf_counter()
        # workers with no extension to run (the build's tail, where nearly every sample is
        # covered) roll out a share of the block; each loop's verdict is the same wherever it runs
        idle = 0
        if self.pool is not None and self.pool.size > 1:
            idle = self.pool.size - self.pool.running([e.handle for e in self.pending if e.x_s is not None])
        shared = None
        if idle > 0:
            if self._tree_snap is None or self._tree_snap[0] != (id(tree), self.version):
                self._tree_snap = ((id(tree), self.version), Shared(tree))   # sent once per version
            shared = self._tree_snap[1]
        self.sampler.refill(tree, self.pool, idle, shared, self.stop)
        self.rep.time_breakdown_s["verify"] += time.perf_counter() - t

    def _exclude(self, tree: Tree, x_s: np.ndarray) -> list:
        """Exclude x_s from the funnels that hold it; returns how to take that back."""
        fl = tree.flat()
        undo = [(int(fl.piece[r]), int(fl.index[r]), float(fl.rho[r])) for r in tree.containing(x_s)]
        tree.exclude(x_s, self.opts.verifier_options.shrink)
        self.version += 1
        return undo

    def draw(self, tree: Tree, bound: int) -> Entry:
        """One entry drawn against ``tree``: samples from the sampling region, skipped when covered,
        or (tree falsification) taken from the queue, the held ones that the tree took to the goal
        counted as covered and the others excluded from the funnels that held them; up to the first
        sample to connect, with its extension seed.  It ends before one once ``bound`` (the streak
        if every uncommitted sample failed) reaches MAXITER, or ``max_samples`` are drawn, or
        (tree falsification) the queue runs out."""
        opts = self.opts
        e = Entry(self.sampler.state(), len(tree.pieces), bound)
        if self.sampler.empty:
            self.refill(tree)
        while self.drawn < opts.max_samples:
            drawn = self.sampler.draw()
            if drawn is None:
                break
            x_s, held, reached = drawn
            self.drawn += 1
            kind = self.coverage(tree, x_s, held, reached)
            if held and not reached:
                e.falsified = True
                e.undo = self._exclude(tree, x_s)
            if kind is None:
                e.x_s, e.seed = x_s, [opts.seed, self.drawn]
                break
            e.covered.append(kind)
            bound += 1
            if bound >= opts.max_iter:
                break
        return e

    def _shared(self, tree: Tree):
        """The snapshot every extension drawn against ``tree`` takes, made once per tree version."""
        if tree is self.tree and self._snap is not None and self._snap[0] == self.version:
            return self._snap[1]
        snap = snapshot(tree, with_tree=to_goal(self.sys, self.opts))
        shared = Shared(ExtensionContext(self.sys, snap, self.opts, self.stop))
        if tree is self.tree:
            self._snap = (self.version, shared)
        return shared

    def _push(self, pool, tree: Tree, e: Entry) -> None:
        self.pending.append(e)
        if e.x_s is not None:
            e.handle = pool.submit(run_extension, self._shared(tree), e.x_s, e.seed)

    def fill(self, pool, lag: int) -> None:
        """Draw entries, and submit their extensions, while fewer than ``lag + 1`` extensions are
        uncommitted and the build may draw (see :func:`build`)."""
        opts = self.opts
        while (sum(e.x_s is not None for e in self.pending) <= lag and self.drawn < opts.max_samples
               and self.bound < opts.max_iter and self.tree.n_nodes < opts.max_nodes and not self.stop()):
            e = self.draw(self.tree, self.bound)
            self.bound += e.samples
            self._push(pool, self.tree, e)

    def redraw(self, pool) -> None:
        """A resumed build's draws that were in flight at its checkpoint, made again as they were
        first made: each against the tree's first pieces as they were then (the checkpoint's tree
        holds none of these draws' exclusions), with the streak's bound it had then."""
        if not self.replay:
            return
        excluded = False
        for n, bound in self.replay:
            # the tree as it stood then (a commit only ever adds pieces at the end), sharing them
            t = self.tree
            view = t.first(n)
            e = self.draw(view, bound)
            excluded |= bool(e.undo)
            self._push(pool, view, e)
        if excluded:
            # the exclusions changed pieces the tree shares with the views: a fresh flat view
            self.tree.changed()
            self.version += 1
        self.replay = []
        self.bound = self.streak + sum(e.samples for e in self.pending)

    # ---- committing ---------------------------------------------------------------------------
    def commit(self, ext: Extension | None) -> None:
        """The oldest entry, with its extension's result: its covered samples counted, its branch
        added (a branch planned against an older snapshot is still valid: the tree only grows) or
        its failure counted."""
        e = self.pending.popleft()
        opts, rep, tree = self.opts, self.rep, self.tree
        for kind in e.covered:
            rep.samples += 1
            if kind == "recovered":
                rep.samples_recovered += 1
            else:
                rep.samples_inside += 1
            self.streak += 1
        if e.x_s is not None:
            rep.samples += 1
            if e.falsified:
                rep.samples_falsified += 1
            for k, v in ext.timings.items():
                rep.time_breakdown_s[k] += v
            if ext.success and (self.falsify or not (opts.skip_covered and tree.contains(e.x_s))):
                tree.add_node(ext.sols, ext.rhos, ext.parent_row,
                              impacts=[True] * (len(ext.sols) - 1), forms=ext.forms)
                self.version += 1
                self.streak = 0
                rep.nodes_added_at.append(rep.samples)
            elif ext.success:
                rep.samples_inside += 1
                self.streak += 1
            else:
                rep.samples_failed += 1
                key = ext.outcome.value
                rep.failure_reasons[key] = rep.failure_reasons.get(key, 0) + 1
                self.streak += 1
        rep.nodes = tree.n_nodes
        rep.longest_streak = max(rep.longest_streak, self.streak)
        self.bound = self.streak + sum(p.samples for p in self.pending)


def _sampler(sys: System, opts: BuildOptions, rng: np.random.Generator, queue=()) -> Sampler:
    return Sampler(sys, rng, queue, falsifies(sys, opts), opts.falsify_block)
