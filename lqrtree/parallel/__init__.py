"""Where extensions run: in process, in local worker processes, or as Ray tasks.

``--workers N`` runs the build's extensions in N local processes (``--executor processes``) or as
Ray tasks (``--executor ray``, on a local Ray or the cluster at ``--address``).  The planner
submits them one at a time (:meth:`Executor.submit`) and takes their results in its own order
(:meth:`Executor.wait`, :meth:`Executor.result`), so a build depends only on the seed and the
number of workers, not on the executor or on which result came back first.

An argument that many tasks take — the tree's snapshot — is wrapped in :class:`Shared`: a local
worker gets it once (its pickle is made once and sent to each worker that does not hold it yet;
a worker keeps the last two), Ray gets it once (``ray.put``).

A local worker that dies (the kernel's OOM killer, a ``kill -9``) is replaced by a new one, started
the same way, and its task runs again there, at most :data:`RETRIES` more times: a task's result
depends only on its arguments, and the planner takes results in its own order, so the tree is the
one of a build in which nothing died.  On Ray, Ray itself runs a task again whose worker died
(``max_retries``).

Each worker's numerical thread pools (OpenBLAS, OpenMP, MKL) are pinned to one thread, and so are
the building process's while it builds, with or without workers: the matrices are small, and a
pool left free spins a second thread that takes a core's share from the work (N workers then find
fewer than N free cores; a one-process build on a busy machine does less work per CPU second).
"""
from __future__ import annotations

import os

from .base import EXECUTORS, RETRIES, THREAD_VARS, Executor, Shared
from .processes import Processes
from .ray import RayTasks

__all__ = ["EXECUTORS", "RETRIES", "THREAD_VARS", "Executor", "Shared", "make_executor"]


def make_executor(workers: int, executor: str | None = None, address: str | None = None) -> Executor:
    """The executor of a build.  ``executor`` None: ``LQRTREE_RAY=1`` picks Ray, else processes;
    ``address`` None: ``RAY_ADDRESS`` if set (environment aliases of the options)."""
    executor = executor or ("ray" if os.environ.get("LQRTREE_RAY") == "1" else "processes")
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r} (choose from {', '.join(EXECUTORS)})")
    if executor == "ray":
        return RayTasks(max(workers, 1), address or os.environ.get("RAY_ADDRESS"))
    if workers <= 1:
        return Executor()
    return Processes(workers)
