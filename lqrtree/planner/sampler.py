"""The small objects Alg. 2's loop is made of, as OMPL passes samplers and checks to its planners:
where the samples come from (:class:`Sampler`) and whether one is covered already
(:class:`Coverage`).  The nearest row is :meth:`lqrtree.planner.snapshot.Snapshot.nearest`, a
branch's certificate :func:`lqrtree.planner.branch.verify_branch`'s."""
from __future__ import annotations

import time
from collections import deque

import numpy as np

from ..evaluation import rollouts, success
from ..policy import BatchPolicy
from ..stopping import NEVER, StopCondition, Stopped
from ..systems.base import System
from ..tree import Tree


class Sampler:
    """Uniform samples of the system's sampling region (Alg. 2's), or, with tree falsification
    (Reist & Tedrake), samples taken from a queue of such draws, each with whether a funnel holds
    it and whether the tree's policy takes it to the goal, refilled a block at a time against the
    tree as it stands then (:func:`falsification_block`).  Its :meth:`state` is what a checkpoint
    saves of it."""

    def __init__(self, sys: System, rng: np.random.Generator, queue=(), falsify: bool = False,
                 block: int = 64):
        self.sys, self.rng, self.falsify, self.block = sys, rng, falsify, block
        self.queue = deque(queue)

    def state(self) -> tuple:
        """(random state, queue): where the draws stand."""
        return self.rng.bit_generator.state, list(self.queue)

    def restore(self, state: tuple) -> None:
        self.rng.bit_generator.state, self.queue = state[0], deque(state[1])

    @property
    def empty(self) -> bool:
        """Tree falsification with no sample left in the queue: :meth:`refill` first."""
        return self.falsify and not self.queue

    def refill(self, tree: Tree, pool=None, helpers: int = 0, shared=None, stop: StopCondition = NEVER) -> None:
        """A block of draws with the tree's verdicts (``helpers`` idle workers of ``pool`` roll
        out a share, ``shared``: the tree as sent to them); on :class:`Stopped` no draw is made."""
        before = self.state()
        try:
            self.queue.extend(falsification_block(tree, self.sys, self.rng, self.block, pool, helpers,
                                                  shared, stop))
        except Stopped:
            self.restore(before)
            raise

    def draw(self):
        """The next sample: (x, held, reached), held and reached None without falsification;
        None when the queue is empty."""
        if self.falsify:
            return self.queue.popleft() if self.queue else None
        return self.sys.sample_states(self.sys.sample_region, self.rng), None, None


class Coverage:
    """Whether a drawn sample needs no branch: ``"inside"`` a verified funnel (``tree.contains``;
    tree falsification: held by one whose rollout reached the goal) or ``"recovered"`` by the
    tree's policy through entry by simulation (``skip_recovered``: a candidate's model rollout
    walks into the goal); None otherwise.  ``timings``: the report's breakdown, whose ``verify``
    the entry's rollouts count in."""

    def __init__(self, skip_covered: bool, skip_recovered: bool, timings: dict):
        self.skip_covered, self.skip_recovered, self.timings = skip_covered, skip_recovered, timings
        self.policy = None               #: the entry policy, kept while the tree's flat arrays are the same

    def __call__(self, tree: Tree, x: np.ndarray, held=None, reached=None) -> str | None:
        if held is not None:             # tree falsification's verdict, drawn with the sample
            return "inside" if held and reached else None
        if self.skip_covered and tree.contains(x):
            return "inside"
        if self.skip_recovered and self.recovered(tree, x):
            return "recovered"
        return None

    def recovered(self, tree: Tree, x: np.ndarray) -> bool:
        """Whether entry by simulation finds a chain of the tree that walks x into the goal."""
        t = time.perf_counter()
        pol = self.policy
        if pol is None or pol.fl is not tree.flat():
            pol = self.policy = BatchPolicy(tree, entry=True)
        pol.reset(1)
        found = bool(pol.chooser.choose(pol, x[None], 0.0)[1][0])
        self.timings["verify"] += time.perf_counter() - t
        return found


def reach(tree: Tree, X: np.ndarray) -> np.ndarray:
    """Whether the tree's policy takes each state to the goal (one vectorised rollout, the
    evaluation's horizon and success test; each loop's verdict is its own)."""
    return success(tree, rollouts(tree, X))


def falsification_block(tree: Tree, sys: System, rng: np.random.Generator, k: int, pool=None,
                        helpers: int = 0, shared=None, stop: StopCondition = NEVER):
    """k samples, whether a funnel holds each, and whether the tree's policy takes the held ones
    to the goal (:func:`reach`); ``helpers`` idle workers of ``pool`` roll out a share of them
    (``shared``: the tree as a :class:`lqrtree.parallel.Shared`); raises
    :class:`~lqrtree.stopping.Stopped` when ``stop`` ends the wait for a helper's share."""
    X = np.stack([sys.sample_states(sys.sample_region, rng) for _ in range(k)])
    held = np.array([tree.contains(x) for x in X], dtype=bool)
    reached = np.zeros(k, dtype=bool)
    if held.any():
        parts = np.array_split(X[held], helpers + 1) if helpers > 0 and held.sum() >= 8 else [X[held]]
        handles = [pool.submit(reach, shared, P) for P in parts[1:]]
        out = [reach(tree, parts[0])]
        for h in handles:
            if not pool.wait(h, stop):
                raise Stopped("stopped while the falsification block's rollouts were out")
            out.append(pool.result(h))
        reached[held] = np.concatenate(out)
    return list(zip(X, held, reached))
