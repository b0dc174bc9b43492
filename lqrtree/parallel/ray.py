"""Ray tasks (``--executor ray``): on a private local Ray or the cluster at ``--address``; a
:class:`~lqrtree.parallel.base.Shared` argument put in the object store once; a task whose worker
dies run again by Ray."""
from __future__ import annotations

import socket
from collections import OrderedDict

from .base import POLL_S, RETRIES, WORKER_CACHE, Executor, Shared, single_thread_env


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


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


class RayTasks(Executor):
    """Ray tasks of one CPU each; a :class:`Shared` argument is put in the object store once.
    A task whose worker process dies is run again by Ray (``max_retries``: its owner, this
    process, submits it anew), up to :data:`RETRIES` times; a task's own exception is not."""

    def __init__(self, workers: int, address: str | None):
        try:
            import ray
        except ImportError:
            raise RuntimeError("--executor ray needs Ray: pip install 'lqrtree[cluster]'") from None
        self.ray = ray
        self.size = workers
        self._owner = not ray.is_initialized()
        if self._owner:
            env = {"env_vars": single_thread_env()}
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
                                   f"{_first_line(exc)}") from None
        super().__init__()
        self._remote = {}
        self._put = OrderedDict()      #: Shared key -> object ref, the newest few
        self._outstanding = set()      #: refs submitted and not yet taken

    def _arg(self, a):
        if not isinstance(a, Shared):
            return a
        ref = self._put.get(a.key)
        if ref is None:
            ref = self._put[a.key] = self.ray.put(a.value)
            while len(self._put) > WORKER_CACHE:     # tasks hold their own references
                self._put.popitem(last=False)
        return ref

    def submit(self, fn, *args):
        r = self._remote.get(fn)
        if r is None:
            r = self._remote[fn] = self.ray.remote(num_cpus=1, max_retries=RETRIES)(fn)
        ref = r.remote(*[self._arg(a) for a in args])
        self._outstanding.add(ref)
        return ref

    def wait(self, handle, stop=None) -> bool:
        while True:
            ready, _ = self.ray.wait([handle], num_returns=1, timeout=POLL_S)
            if ready:
                return True
            if stop is not None and stop():
                return False

    def running(self, handles) -> int:
        handles = list(handles)
        if not handles:
            return 0
        ready, _ = self.ray.wait(handles, num_returns=len(handles), timeout=0)
        return len(handles) - len(ready)

    def result(self, handle):
        self._outstanding.discard(handle)
        errors = self.ray.exceptions
        try:
            return self.ray.get(handle)
        except errors.RayTaskError:
            raise                        # the task's own exception (as the task's type, too)
        except errors.WorkerCrashedError:
            raise RuntimeError(f"a Ray worker process ended unexpectedly on each of the {RETRIES + 1} "
                               f"tries of one task") from None
        except errors.RayError as exc:   # e.g. the node that held the task's result died
            raise RuntimeError(f"a Ray task failed: {_first_line(exc)}") from None

    def close(self):
        for ref in self._outstanding:
            self.ray.cancel(ref, force=True)
        self._outstanding.clear()
        self._put.clear()
        if self._owner:
            self.ray.shutdown()
        super().close()
