"""Growing the tree (the paper's Alg. 2): sample, skip if covered, connect to the nearest node by
collocation, stabilise by TVLQR with the parent's funnel as final cost, verify, add; stop after
MAXITER consecutive samples that were covered or failed.

Each extension is a pure function of (tree snapshot, sample, seed) —
:func:`lqrtree.planner.extend.extend` — so that several can run at once in worker processes;
:func:`build` keeps a sliding window of them in flight, draws and commits them in one order that
no timing changes, and so keeps a build reproducible for a given seed and number of workers.

When to stop is a value passed in (:class:`lqrtree.stopping.StopCondition`), handed to every
extension and from there to every solve, in a worker or not; what a build needs besides its tree to
go on where it stopped is another (:class:`~lqrtree.planner.report.BuildState`, written with each
checkpoint).
"""
from __future__ import annotations

import signal
import threading
import time

from ..goal import Goal
from ..parallel import make_executor
from ..stopping import StopCondition, Stopped
from ..systems import System, get_system
from ..tree import Tree
from .branch import to_goal
from .options import BuildOptions, window
from .report import BuildReport, BuildState, finish
from .run import Run


def build(system: System | str, opts: BuildOptions | None = None, *, progress=None,
          checkpoint=None, checkpoint_every_s: float = 30.0, goal: Goal | None = None,
          resume: tuple[Tree, BuildState] | None = None, stop: StopCondition | None = None,
          executor: str | None = None, address: str | None = None,
          pool=None) -> tuple[Tree, BuildReport]:
    """Grow a tree (Alg. 2).  ``progress(report, streak, max_iter)`` is called after each commit
    of an extension; ``checkpoint(tree, report, state)`` now and then (after a commit) and at the
    end, with the :class:`BuildState` to resume from.  Ctrl-C stops cleanly: the partial tree and
    its report are returned with ``interrupted=True``.  ``goal``: the goal to grow from
    (:func:`lqrtree.goal.certify.make_goal`) instead of making one (a walker's goal takes about
    two minutes).  ``resume``: a checkpoint's (tree, state) to go on from.  ``stop``: when to
    end (default: ``opts.time_limit_s`` from now, or the first Ctrl-C); on a resumed build the
    time limit counts from the resume, and the report's ``wall_time_s`` adds up all runs.
    ``executor``/``address``: where the workers run (:func:`lqrtree.parallel.make_executor`);
    ``pool``: an executor already started for ``opts.workers`` (used, not closed).

    The draws and the commits form one sequence that no timing changes (a sliding window of
    W = :func:`window` extensions):

    * The samples are drawn in order, each one's skip test (``tree.contains``, entry by
      simulation, or the falsification queue's verdict) made against the tree as it stands when
      it is drawn.  A sample to connect is an *extension*, numbered k = 0, 1, … in draw order;
      the covered samples drawn before it go with it (an *entry*).
    * The parent draws entries while fewer than W + 1 extensions are uncommitted, then commits
      the oldest entry — waiting for its extension's result, which may come back before or after
      the others' — and draws again.  So extension k's entry is drawn, and its tree snapshot
      taken, right after extension k − W − 1 is committed: against the tree holding the results
      of exactly the extensions < k − W.  Results are committed strictly in draw order (one that
      comes back early waits in the pool), by the rule of :meth:`~lqrtree.planner.run.Run.commit`: a successful
      branch whose sample a funnel now holds counts as inside, not added.
    * The report's counters and the streak of consecutive covered-or-failed samples count a
      sample when it is committed.  The draws stop, until a commit says more, while the streak
      would reach MAXITER if every uncommitted sample failed, once ``max_samples`` are drawn, and
      once the tree has ``max_nodes``; the build ends at the first commit that reaches MAXITER or
      ``max_nodes``, or when nothing is left to draw or commit.
    * Tree falsification: a sample is excluded from the funnels that hold it when it is drawn
      (before its snapshot), and the queue is refilled, against the tree as it stands then, when
      an entry starts on an empty one; an entry ends when the queue runs out.

    With one worker (W = 0) each entry is drawn after the previous one is committed: the tree
    of a batch of one, as before.  A checkpoint is taken after a commit; the draws beyond it are
    made again on resume (:class:`BuildState`).  A stop (time limit, Ctrl-C) discards what was
    not committed: the results in flight, their draws (their exclusions taken back) and their
    counts."""
    sys = get_system(system) if isinstance(system, str) else system
    opts = opts or BuildOptions()
    opts.check(sys)
    lag = window(opts)
    t_start = time.perf_counter()        # the report's wall time counts the workers' start too
    if stop is None:
        stop = StopCondition.after(opts.time_limit_s)
    own_pool = pool is None
    if own_pool:
        pool = make_executor(opts.workers, executor, address)
        # the workers start (imports, ~1 s each) while this process makes the goal or reads its
        # state (a pool passed in is the caller's to warm)
        pool.warm(block=False)
    try:
        run = (Run.resumed(sys, opts, *resume, t_start=t_start) if resume is not None
               else Run.fresh(sys, opts, goal, t_start=t_start))
    except BaseException:
        if own_pool:
            pool.close()
        raise
    run.stop, run.pool = stop, pool
    run.tree.meta = {**run.tree.meta, "build_options": opts.to_json(), "system_description": sys.describe()}
    if run.falsify:
        run.tree.by_cost = True                    # see Tracker.lookup
    if to_goal(sys, opts):
        run.tree.commit = True                     # see Tracker.enter_rows
    if checkpoint is not None and resume is None:   # the goal alone is already a usable tree
        run.save(checkpoint)
    last_ck = time.perf_counter()
    previous = _catch_sigint(stop)
    try:
        run.redraw(pool)
        while True:
            run.fill(pool, lag)
            if not run.pending:
                break
            entry, ext = run.pending[0], None
            if entry.x_s is not None:
                if not pool.wait(entry.handle, stop):
                    break                # interrupted or out of time: what is in flight does not count
                ext = pool.result(entry.handle)
                if stop():
                    break
            run.commit(ext)
            if progress is not None and ext is not None:
                progress(run.rep, run.streak, opts.max_iter)
            if run.streak >= opts.max_iter or run.tree.n_nodes >= opts.max_nodes:
                break
            if checkpoint is not None and time.perf_counter() - last_ck > checkpoint_every_s:
                run.save(checkpoint)
                last_ck = time.perf_counter()
        run.rep.converged = run.streak >= opts.max_iter
    except KeyboardInterrupt:
        run.rep.interrupted = True
    except Stopped:                  # a falsification block cut short by the stop condition
        pass
    finally:
        if own_pool:
            pool.close()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    if stop.interrupted:
        run.rep.interrupted = True
        run.rep.converged = False
    run.rep.nodes = run.tree.n_nodes
    if checkpoint is not None:
        # before the draws in flight are discarded: the state names them (BuildState.replay), so
        # a resume makes them again as they were first made
        run.save(checkpoint)
    run.discard()
    if checkpoint is None:
        finish(run.rep, run.t_start)
        run.tree.meta["build_report"] = run.rep.to_json()
    return run.tree, run.rep


def _catch_sigint(stop: StopCondition):
    """In the main thread, the first Ctrl-C sets ``stop``'s interrupt (the build ends after the
    commit under way) and a second one stops right now; returns the handler it replaced (None:
    none set)."""
    if threading.current_thread() is not threading.main_thread() or stop.interrupt is None:
        return None

    def on_sigint(signum, frame):
        if stop.interrupted:             # a second Ctrl-C: stop right now
            raise KeyboardInterrupt
        stop.interrupt.set()
    return signal.signal(signal.SIGINT, on_sigint)
