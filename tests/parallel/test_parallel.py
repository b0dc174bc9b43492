"""The executors (lqrtree.parallel): results taken in the planner's order whatever order they come
back in, a shared argument sent to each worker once, a stop that ends the wait, and a windowed
build whose tree does not depend on which extension came back first."""
import os
import time

import numpy as np
import pytest

from lqrtree import parallel
from lqrtree.parallel import Executor, Shared, make_executor

#: unpicklings of a _Counted in this process (a worker's own count)
_LOADS = [0]


class _Counted:
    """A value that counts how often a process unpickles one."""

    def __init__(self, data):
        self.data = data

    def __reduce__(self):
        return (_loaded, (self.data,))


def _loaded(data):
    _LOADS[0] += 1
    return _Counted(data)


def _task(shared, i, delay):
    time.sleep(delay)
    return i, os.getpid(), _LOADS[0], float(shared.data.sum())


def _boom(x):
    raise ValueError(f"no {x}")


def test_results_in_the_callers_order_and_a_shared_argument_sent_once_per_worker():
    pool = make_executor(2)
    try:
        shared = Shared(_Counted(np.arange(1000.0)))
        # the first task is the slowest: the others come back before it
        handles = [pool.submit(_task, shared, i, 0.5 if i == 0 else 0.01) for i in range(8)]
        out = []
        for h in reversed(handles):                   # taken in any order the caller likes
            assert pool.wait(h)
            out.append(pool.result(h))
        out.reverse()
    finally:
        pool.close()
    assert [i for i, *_ in out] == list(range(8))
    assert all(s == float(np.arange(1000.0).sum()) for *_, s in out)
    pids = {pid for _, pid, _, _ in out}
    assert len(pids) == 2 and os.getpid() not in pids
    assert {loads for _, _, loads, _ in out} == {1}   # each worker unpickled it once


def test_an_exception_in_a_task_is_raised_by_result_and_the_pool_goes_on():
    pool = make_executor(2)
    try:
        h = pool.submit(_boom, 3)
        assert pool.wait(h)
        with pytest.raises(ValueError, match="no 3"):
            pool.result(h)
        assert pool.map(_task, [(Shared(_Counted(np.ones(3))), 1, 0.0)]) [0][3] == 3.0
    finally:
        pool.close()


def test_a_stop_ends_the_wait_and_close_does_not_wait_for_the_task():
    pool = make_executor(2)
    try:
        h = pool.submit(_task, Shared(_Counted(np.ones(3))), 0, 60.0)
        t = time.perf_counter()
        deadline = time.time() + 0.3
        assert not pool.wait(h, stop=lambda: time.time() > deadline)
        assert pool.map(_task, [(Shared(_Counted(np.ones(3))), 1, 60.0)], stop=lambda: True) is None
    finally:
        pool.close()
    assert time.perf_counter() - t < 30.0


def test_in_process_executor_runs_a_task_when_its_result_is_asked_for():
    pool = Executor()
    try:
        h = pool.submit(_task, Shared(_Counted(np.ones(2))), 7, 0.0)
        assert pool.wait(h) and pool.result(h)[0] == 7
    finally:
        pool.close()


def _arrays(tree, tmp_path, name):
    path = tmp_path / f"{name}.npz"
    tree.save(path)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "metadata"}


def _assert_same_build(tree, rep, lazy, lazy_rep, tmp_path):
    """The same tree file's arrays and the same report (times aside)."""
    a, b = _arrays(tree, tmp_path, "procs"), _arrays(lazy, tmp_path, "lazy")
    assert a.keys() == b.keys() and len(a["piece_table"]) > 1
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert rep.to_json() | {"wall_time_s": 0, "time_breakdown_s": 0} == \
        lazy_rep.to_json() | {"wall_time_s": 0, "time_breakdown_s": 0}


def test_a_windowed_build_does_not_depend_on_when_results_come_back(tmp_path, monkeypatch):
    # two workers in processes, against the same window run in process (each extension then runs
    # only when the planner takes its result: the latest any result can come back)
    from lqrtree.planner import build_options
    from lqrtree.planner import build, window
    from lqrtree.systems import Pendulum
    sys_ = Pendulum()
    opts = build_options(sys_, seed=5, max_iter=40, workers=2)
    assert window(opts) == 4
    tree, rep = build(sys_, opts)
    monkeypatch.setattr(parallel, "make_executor", lambda *a, **k: Executor())
    lazy, lazy_rep = build(sys_, opts)
    _assert_same_build(tree, rep, lazy, lazy_rep, tmp_path)


def test_a_falsifying_build_shares_its_rollouts_with_idle_workers_and_grows_the_same_tree(tmp_path, monkeypatch):
    # the cart-pole's falsification blocks: idle workers roll out a share of the held samples
    # (planner.sampler.falsification_block's helpers); the tree is the one of the same window in process
    from lqrtree import planner
    from lqrtree.planner import build_options
    from lqrtree.planner import build
    from lqrtree.systems import get_system
    sys_ = get_system("cart-pole")
    opts = build_options(sys_, seed=3, max_iter=25, max_samples=120, falsify_block=16, workers=2)
    helpers, block = [], planner.sampler.falsification_block

    def spy(*args):
        helpers.append(args[5] if len(args) > 5 else 0)
        return block(*args)
    monkeypatch.setattr(planner.sampler, "falsification_block", spy)
    tree, rep = build(sys_, opts)
    assert rep.samples_inside > 0 and max(helpers) >= 1     # some blocks were shared
    monkeypatch.setattr(parallel, "make_executor", lambda *a, **k: Executor())
    lazy, lazy_rep = build(sys_, opts)
    _assert_same_build(tree, rep, lazy, lazy_rep, tmp_path)
