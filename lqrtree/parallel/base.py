"""What every executor shares: values sent once per worker (:class:`Shared`), a task's call, the
executor's interface (:class:`Executor`, which runs tasks in process), the worker side of the
process pool, and the numerical thread pools pinned to one thread."""
from __future__ import annotations

import itertools
import logging
import os
import pickle

#: environment variables read by the numerical libraries when they load
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
EXECUTORS = ("processes", "ray")
#: how often a waiting parent looks at the stop condition [s]
POLL_S = 0.1
#: shared values a local worker keeps (the newest; a task names one it was sent before)
WORKER_CACHE = 2
#: times a task whose worker died runs again (on a new worker; Ray: its ``max_retries``) before
#: its result is an error: a task that kills every worker it runs on must end the build
RETRIES = 3
keys = itertools.count()
log = logging.getLogger(__name__)


class Shared:
    """A task argument that many tasks take: sent to each worker once, not with every task.
    Immutable once made (it may be pickled later, in another thread)."""

    __slots__ = ("key", "value", "_payload")

    def __init__(self, value):
        self.key = next(keys)
        self.value = value
        self._payload = None

    def payload(self) -> bytes:
        """The value's pickle, made once."""
        if self._payload is None:
            self._payload = pickle.dumps(self.value, protocol=pickle.HIGHEST_PROTOCOL)
        return self._payload


class Ref:
    """What a task carries to a local worker in place of a :class:`Shared` it holds."""

    __slots__ = ("key",)

    def __init__(self, key):
        self.key = key


def single_thread_env() -> dict:
    return {v: "1" for v in THREAD_VARS}


def limit_threads():
    """Pin the thread pools of the libraries already loaded in this process (None without
    threadpoolctl); returns the limiter, whose ``restore_original_limits()`` undoes it."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=1)


class Call:
    __slots__ = ("fn", "args")

    def __init__(self, fn, args):
        self.fn, self.args = fn, args


class Executor:
    """In process, its thread pools pinned until :meth:`close`: a submitted task runs when its
    result is asked for."""

    #: how many tasks run at once
    size = 1

    def __init__(self):
        self._limiter = limit_threads()

    def submit(self, fn, *args):
        """Start ``fn(*args)`` (a :class:`Shared` argument stands for its value); returns a handle
        for :meth:`wait` and :meth:`result`."""
        return Call(fn, [a.value if isinstance(a, Shared) else a for a in args])

    def wait(self, handle, stop=None) -> bool:
        """Wait for a submitted task: True once its result is in, False once ``stop()`` holds first."""
        return True

    def result(self, handle):
        """The task's return value (its exception raised here), once :meth:`wait` said True."""
        return handle.fn(*handle.args)

    def running(self, handles) -> int:
        """How many of these submitted tasks have not ended yet (in process: none runs before
        its result is asked for)."""
        return 0

    def warm(self, block: bool = True) -> None:
        """Have every worker load what extensions run (imports of pydrake, the solvers and the
        kernels: ~1 s per fresh process) before the first task needs it; ``block``: wait until
        all have.  In process (and on Ray, whose workers are started by Ray) nothing to do."""

    def map(self, fn, arg_lists, stop=None):
        """``[fn(*a) for a in arg_lists]`` in order; None once ``stop()`` holds before all are back."""
        handles = [self.submit(fn, *a) for a in arg_lists]
        out = []
        for h in handles:
            if not self.wait(h, stop):
                return None
            out.append(self.result(h))
        return out

    def close(self):
        if self._limiter is not None:
            self._limiter.restore_original_limits()


def warm_up() -> None:
    """What a worker's first extension would import, loaded ahead of it."""
    import importlib
    importlib.import_module("lqrtree.planner")   # pydrake, the solvers, numba, the kernels


def init_worker():
    # Ctrl-C is the parent's to handle: it stops the build and saves the tree
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.update(single_thread_env())
    limit_threads()          # libraries a forkserver loaded before the variables were set


def serve(conn):
    """A local worker: takes shared values and tasks from its pipe, sends each task's outcome
    back; ends when the pipe closes or says None."""
    init_worker()
    held = {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        if msg[0] == "put":
            _, key, payload, drop = msg
            for k in drop:
                held.pop(k, None)
            held[key] = pickle.loads(payload)
            continue
        _, ticket, fn, args = msg
        try:
            out = (ticket, True, fn(*[held[a.key] if isinstance(a, Ref) else a for a in args]))
        except Exception as exc:
            out = (ticket, False, exc)
        try:
            conn.send(out)
        except (OSError, ValueError):
            return
        except Exception as exc:      # an outcome that does not pickle
            conn.send((ticket, False, RuntimeError(f"a worker's result could not be sent back: {exc!r}")))
