"""Where extensions run: in process, in local worker processes, or as Ray tasks.

``--workers N`` maps each batch of N samples over N local processes (``--executor processes``) or
N Ray tasks (``--executor ray``, on a local Ray or the cluster at ``--address``).  Results come
back in sample order, so a build depends only on the seed and the number of workers, not on the
executor.

Each worker's numerical thread pools (OpenBLAS, OpenMP, MKL) are pinned to one thread, and so are
the building process's while it builds, with or without workers: the matrices are small, and a
pool left free spins a second thread that takes a core's share from the work (N workers then find
fewer than N free cores; a one-process build on a busy machine does less work per CPU second).
"""
from __future__ import annotations

import concurrent.futures as cf
import os
import socket

#: environment variables read by the numerical libraries when they load
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
EXECUTORS = ("processes", "ray")
#: how often a waiting parent looks at the stop condition [s]
_POLL_S = 0.1


def _single_thread_env() -> dict:
    return {v: "1" for v in THREAD_VARS}


def _limit_threads():
    """Pin the thread pools of the libraries already loaded in this process (None without
    threadpoolctl); returns the limiter, whose ``restore_original_limits()`` undoes it."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=1)


class Executor:
    """In process, its thread pools pinned until :meth:`close`."""

    def __init__(self):
        self._limiter = _limit_threads()

    def map(self, fn, arg_lists, stop=None):
        """``[fn(*a) for a in arg_lists]`` in order; None once ``stop()`` holds before all are back."""
        return [fn(*a) for a in arg_lists]

    def close(self):
        if self._limiter is not None:
            self._limiter.restore_original_limits()


def _init_worker():
    # Ctrl-C is the parent's to handle: it stops the build and saves the tree
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.update(_single_thread_env())
    _limit_threads()          # libraries a forkserver loaded before the variables were set


class _Processes(Executor):
    def __init__(self, workers: int):
        import multiprocessing as mp
        # the forkserver (and through it every worker) starts with the parent's environment
        self._env = {v: os.environ.get(v) for v in THREAD_VARS}
        os.environ.update(_single_thread_env())
        super().__init__()
        # forkserver: workers never inherit a half-initialised solver from the parent
        self.pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("forkserver"),
                                           initializer=_init_worker)
        self._abandoned = []

    def map(self, fn, arg_lists, stop=None):
        futs = [self.pool.submit(fn, *a) for a in arg_lists]
        self._abandoned = futs           # until all are back (a second Ctrl-C raises in between)
        pending = set(futs)
        while pending:
            _, pending = cf.wait(pending, timeout=_POLL_S)
            if pending and stop is not None and stop():
                return None
        self._abandoned = []
        return [f.result() for f in futs]

    def close(self):
        self.pool.shutdown(wait=False, cancel_futures=True)
        if any(not f.done() for f in self._abandoned):
            # an interrupted build does not wait for its workers' solves: their results are
            # discarded anyway (ProcessPoolExecutor has no public way to end them)
            procs = getattr(self.pool, "_processes", None) or {}
            for p in list(procs.values()):
                p.terminate()
        self.pool.shutdown(wait=True)
        super().close()
        for v, old in self._env.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def _reachable(address: str, timeout_s: float = 10.0) -> None:
    """Raise RuntimeError when nothing listens at a ``[ray://]host:port`` address: ray.init
    itself keeps retrying an address that does not answer for minutes."""
    host, _, port = address.split("://")[-1].rpartition(":")
    if not host or not port.isdigit():
        return                           # e.g. "auto": Ray resolves it
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise RuntimeError(f"cannot reach Ray at {address}: {exc.strerror or exc}") from None


class _Ray(Executor):
    def __init__(self, workers: int, address: str | None):
        try:
            import ray
        except ImportError:
            raise RuntimeError("--executor ray needs Ray: pip install 'lqrtree[cluster]'") from None
        self.ray = ray
        self._owner = not ray.is_initialized()
        if self._owner:
            env = {"env_vars": _single_thread_env()}
            if address:
                _reachable(address)
            try:
                if address:
                    ray.init(address=address, runtime_env=env, log_to_driver=False)
                else:            # a private local Ray with one CPU per worker
                    ray.init(address="local", num_cpus=workers, runtime_env=env, log_to_driver=False,
                             include_dashboard=False)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                raise RuntimeError(f"cannot start or reach Ray at {address or 'a local instance'}: "
                                   f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        super().__init__()
        self._remote = {}
        self._abandoned = []

    def map(self, fn, arg_lists, stop=None):
        r = self._remote.setdefault(fn, self.ray.remote(num_cpus=1)(fn))
        refs = [r.remote(*a) for a in arg_lists]
        self._abandoned = refs
        pending = list(refs)
        while pending:
            _, pending = self.ray.wait(pending, num_returns=len(pending), timeout=_POLL_S)
            if pending and stop is not None and stop():
                return None
        self._abandoned = []
        return self.ray.get(refs)

    def close(self):
        for ref in self._abandoned:
            self.ray.cancel(ref, force=True)
        if self._owner:
            self.ray.shutdown()
        super().close()


def make_executor(workers: int, executor: str | None = None, address: str | None = None) -> Executor:
    """The executor of a build.  ``executor`` None: ``LQRTREE_RAY=1`` picks Ray, else processes;
    ``address`` None: ``RAY_ADDRESS`` if set (environment aliases of the options)."""
    executor = executor or ("ray" if os.environ.get("LQRTREE_RAY") == "1" else "processes")
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r} (choose from {', '.join(EXECUTORS)})")
    if executor == "ray":
        return _Ray(max(workers, 1), address or os.environ.get("RAY_ADDRESS"))
    if workers <= 1:
        return Executor()
    return _Processes(workers)
