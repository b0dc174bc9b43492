"""Local worker processes (``--executor processes``): a sliding window of tasks over N
forkserver processes, each task's result taken back in the planner's order, a dead worker
replaced and its task run again (:data:`~lqrtree.parallel.base.RETRIES` times at most)."""
from __future__ import annotations

import itertools
import os
import threading
from collections import OrderedDict, deque

from .base import (POLL_S, RETRIES, THREAD_VARS, WORKER_CACHE, Executor, Ref, Shared, log, serve,
                   single_thread_env, warm_up)


class Worker:
    __slots__ = ("proc", "conn", "job", "held")

    def __init__(self, proc, conn):
        self.proc, self.conn = proc, conn
        self.job = None                #: (ticket, fn, args) of the task it runs
        self.held = OrderedDict()      #: keys of the shared values it holds, oldest first


class Processes(Executor):
    """N worker processes (forkserver: none inherits a half-initialised solver from the parent).
    A thread of the parent hands each waiting task to the first idle worker, with the shared
    values it does not hold yet, and collects the results; so a worker that finishes takes the
    next task while the parent does its own work.  The same thread replaces a worker that dies
    (:meth:`_replace`)."""

    def __init__(self, workers: int):
        import multiprocessing as mp
        # the forkserver (and through it every worker) starts with the parent's environment
        self._env = {v: os.environ.get(v) for v in THREAD_VARS}
        os.environ.update(single_thread_env())
        super().__init__()
        self._ctx = mp.get_context("forkserver")
        self.size = workers
        self._workers = [self._start() for _ in range(workers)]
        self._wake_r, self._wake_w = self._ctx.Pipe(duplex=False)
        self._cv = threading.Condition()
        self._queue = deque()          #: (ticket, fn, args) not handed to a worker yet
        self._done = {}                #: ticket -> (ok, value)
        self._dropped = set()          #: tickets whose outcome nobody will ask for (warm-ups)
        self._retried = {}             #: ticket -> times it ran again after its worker died
        self._warmed = False           #: warm() was called: a replacement is warmed too
        self._tickets = itertools.count()
        self._closing = False
        self._broken = None            #: why the pool cannot go on
        self._thread = threading.Thread(target=self._dispatch, name="lqrtree-workers", daemon=True)
        self._thread.start()

    def _start(self) -> Worker:
        mine, theirs = self._ctx.Pipe()
        proc = self._ctx.Process(target=serve, args=(theirs,), daemon=True)
        proc.start()
        theirs.close()
        return Worker(proc, mine)

    def submit(self, fn, *args):
        with self._cv:
            if self._broken is not None:
                raise RuntimeError(self._broken)
            ticket = next(self._tickets)
            self._queue.append((ticket, fn, args))
        self._wake_w.send_bytes(b"")
        return ticket

    def warm(self, block: bool = True) -> None:
        with self._cv:
            self._warmed = True
            tickets = [next(self._tickets) for _ in self._workers]
            # queued together, so that the dispatcher hands one to each (idle) worker
            self._queue.extend((t, warm_up, ()) for t in tickets)
            if not block:
                self._dropped.update(tickets)
        self._wake_w.send_bytes(b"")
        for t in tickets if block else ():
            self.wait(t)
            self.result(t)

    def wait(self, handle, stop=None) -> bool:
        with self._cv:
            while handle not in self._done and self._broken is None:
                if stop is not None and stop():
                    return False
                self._cv.wait(POLL_S)
            return True

    def running(self, handles) -> int:
        with self._cv:
            return sum(h not in self._done for h in handles)

    def result(self, handle):
        with self._cv:
            if handle not in self._done:
                raise RuntimeError(self._broken or "result asked for before the task ended")
            ok, value = self._done.pop(handle)
        if not ok:
            raise value
        return value

    # ---- the dispatching thread --------------------------------------------------------------
    def _send(self, w: Worker, ticket, fn, args):
        wire = []
        for a in args:
            if isinstance(a, Shared):
                if a.key not in w.held:
                    drop = []
                    while len(w.held) >= WORKER_CACHE:
                        drop.append(w.held.popitem(last=False)[0])
                    w.conn.send(("put", a.key, a.payload(), drop))
                    w.held[a.key] = True
                wire.append(Ref(a.key))
            else:
                wire.append(a)
        w.conn.send(("task", ticket, fn, wire))

    def _replace(self, w: Worker) -> None:
        """``w`` died: a new worker in its place, started as the others were, and the task it ran
        queued first again, for the next idle worker (an error once it has run again
        :data:`RETRIES` times: a task that kills its worker each time must end the build); the new
        worker of one that died idle gets its warm-up."""
        w.proc.join(1.0)
        w.conn.close()
        code = w.proc.exitcode
        new = self._start()
        with self._cv:
            self._workers[self._workers.index(w)] = new
            if w.job is None:
                if self._warmed:
                    new.job = (next(self._tickets), warm_up, ())
                    self._dropped.add(new.job[0])
            else:
                ticket = w.job[0]
                tries = self._retried.get(ticket, 0)
                if tries >= RETRIES:
                    self._finished(ticket, False, RuntimeError(
                        f"a worker process ended unexpectedly (exit code {code}) on each of the "
                        f"{tries + 1} tries of one task"))
                    return
                self._retried[ticket] = tries + 1
                self._queue.appendleft(w.job)
        if w.job is not None:
            log.warning("lqrtree: worker process %s ended unexpectedly (exit code %s) during a task; "
                         "another runs it again (retry %d of %d)", w.proc.pid, code, tries + 1, RETRIES)
            return
        log.warning("lqrtree: worker process %s ended (exit code %s); started another", w.proc.pid, code)
        if new.job is not None:
            try:
                self._send(new, *new.job)
            except OSError:
                self._replace(new)

    def _finished(self, ticket, ok, value) -> None:
        """A task's outcome in (under the lock)."""
        self._retried.pop(ticket, None)
        if ticket in self._dropped:
            self._dropped.discard(ticket)
        else:
            self._done[ticket] = (ok, value)
        self._cv.notify_all()

    def _dispatch(self):
        from multiprocessing.connection import wait
        try:
            while True:
                with self._cv:
                    if self._closing:
                        return
                    idle = [w for w in self._workers if w.job is None]
                    jobs = []
                    while idle and self._queue:
                        w = idle.pop(0)
                        w.job = self._queue.popleft()
                        jobs.append(w)
                for w in jobs:
                    try:
                        self._send(w, *w.job)
                    except OSError:                # it died before it took the task
                        self._replace(w)
                    except Exception as exc:       # e.g. an argument that does not pickle
                        ticket, w.job = w.job[0], None
                        with self._cv:
                            self._finished(ticket, False, exc)
                workers = list(self._workers)
                # a worker's sentinel: one that dies idle is replaced at once, not at its next task
                ready = set(wait([self._wake_r] + [w.conn for w in workers if w.job is not None]
                                 + [w.proc.sentinel for w in workers]))
                if self._wake_r in ready:
                    self._wake_r.recv_bytes()
                for w in workers:
                    if w.job is not None and (w.conn in ready or w.proc.sentinel in ready):
                        try:
                            if w.conn.poll():
                                ticket, ok, value = w.conn.recv()
                                w.job = None
                                with self._cv:
                                    self._finished(ticket, ok, value)
                        except (EOFError, OSError):
                            self._replace(w)
                            continue
                    if w.proc.sentinel in ready:
                        self._replace(w)
        except Exception as exc:
            with self._cv:
                self._broken = str(exc) if isinstance(exc, RuntimeError) else f"worker pool failed: {exc!r}"
                self._cv.notify_all()

    def close(self):
        with self._cv:
            self._closing = True
        try:
            self._wake_w.send_bytes(b"")
        except OSError:
            pass
        self._thread.join()
        for w in self._workers:
            if w.job is not None or self._broken is not None:
                # an interrupted build does not wait for its workers' solves: their results
                # are discarded anyway
                w.proc.terminate()
            else:
                try:
                    w.conn.send(None)
                except OSError:
                    w.proc.terminate()
        for w in self._workers:
            w.proc.join(10.0)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
        self._wake_r.close()
        self._wake_w.close()
        super().close()
        for v, old in self._env.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old
