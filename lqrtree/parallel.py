"""Where extensions run: in process, in local worker processes, or on a Ray cluster.

``--workers N`` maps each batch of N samples over N local processes; with ``LQRTREE_RAY=1`` (and
``RAY_ADDRESS`` for an existing cluster) the same batch goes to Ray tasks instead.  Results come
back in sample order, so a build depends only on the seed and the number of workers.
"""
from __future__ import annotations

import os


class Executor:
    def map(self, fn, arg_lists):
        return [fn(*a) for a in arg_lists]

    def close(self):
        pass


def _ignore_sigint():
    # Ctrl-C is the parent's to handle: it stops the build and saves the tree
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _Processes(Executor):
    def __init__(self, workers: int):
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing as mp
        # forkserver: workers never inherit a half-initialised solver from the parent
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("forkserver"),
                                        initializer=_ignore_sigint)

    def map(self, fn, arg_lists):
        futs = [self.pool.submit(fn, *a) for a in arg_lists]
        return [f.result() for f in futs]

    def close(self):
        self.pool.shutdown(cancel_futures=True)


class _Ray(Executor):
    def __init__(self, workers: int):
        import ray
        if not ray.is_initialized():
            ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True,
                     log_to_driver=False, **({} if os.environ.get("RAY_ADDRESS") else {"num_cpus": workers}))
        self.ray = ray
        self._remote = {}

    def map(self, fn, arg_lists):
        r = self._remote.setdefault(fn, self.ray.remote(fn))
        return self.ray.get([r.remote(*a) for a in arg_lists])


def make_executor(workers: int) -> Executor:
    if workers <= 1:
        return Executor()
    if os.environ.get("LQRTREE_RAY") == "1":
        return _Ray(workers)
    return _Processes(workers)
