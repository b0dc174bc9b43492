"""Worker processes that die (lqrtree.parallel._Processes): the pool starts another, the task runs
again there with the shared values it needs, a bounded number of times; and a build whose worker
was killed mid-extension grows the tree of one in which nothing died.  And a known gap: a build
stopped with draws in flight does not resume to that tree."""
import json
import logging
import os
import signal
import sys
import time

import numpy as np
import pytest
from killing import ARGS, assert_same_tree_file, build_killing_one, build_whole

from lqrtree.parallel import RETRIES, Shared, make_executor
from lqrtree.systems import Pendulum

def _kill_first_run(marker, shared):
    """Kills its own process the first time it runs (the marker then names that process)."""
    try:
        fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    except FileExistsError:
        return os.getpid(), float(np.sum(shared))
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


def _kill_every_run():
    os.kill(os.getpid(), signal.SIGKILL)


def _pid_when_both_run(folder):
    """This worker's pid, once two tasks run at once (each in its own worker); and whether the
    worker had loaded the planner (its warm-up) before."""
    loaded = "lqrtree.planner" in sys.modules
    os.makedirs(folder, exist_ok=True)
    open(os.path.join(folder, str(os.getpid())), "w").close()
    deadline = time.time() + 60
    while len(os.listdir(folder)) < 2 and time.time() < deadline:
        time.sleep(0.01)
    return os.getpid(), loaded


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_task_whose_worker_dies_runs_again_on_a_new_worker_with_its_shared_value(tmp_path, caplog):
    pool = make_executor(2)
    marker = str(tmp_path / "killed")
    try:
        shared = Shared(np.arange(10.0))
        h = pool.submit(_kill_first_run, marker, shared)
        assert pool.wait(h)
        pid, total = pool.result(h)
        # and the pool still has two workers
        others = pool.map(_pid_when_both_run, [(str(tmp_path / "both"),)] * 2)
    finally:
        pool.close()
    dead = int(open(marker).read())
    assert pid != dead and total == 45.0            # the shared value was sent to the new worker
    assert not _alive(dead)
    assert len({p for p, _ in others}) == 2 and dead not in {p for p, _ in others}
    assert any(f"worker process {dead} ended unexpectedly (exit code -9) during a task" in r.getMessage()
               and r.levelno == logging.WARNING for r in caplog.records)


def test_a_task_that_kills_every_worker_is_an_error_after_the_retries_and_the_pool_goes_on():
    pool = make_executor(2)
    try:
        h = pool.submit(_kill_every_run)
        assert pool.wait(h)
        with pytest.raises(RuntimeError, match=rf"exit code -9\) on each of the {RETRIES + 1} tries"):
            pool.result(h)
        assert pool.map(np.sum, [(np.ones(3),)]) == [3.0]
    finally:
        pool.close()


@pytest.mark.parametrize("which", [0, 1])
def test_an_idle_worker_that_dies_is_replaced_and_warmed(which, tmp_path, caplog):
    pool = make_executor(2)
    try:
        pool.warm()
        pids = {p for p, _ in pool.map(_pid_when_both_run, [(str(tmp_path / "a"),)] * 2)}
        victim = sorted(pids)[which]
        os.kill(victim, signal.SIGKILL)
        deadline = time.time() + 30
        while time.time() < deadline and not any(f"worker process {victim} ended (exit code -9); started"
                                                 in r.getMessage() for r in caplog.records):
            time.sleep(0.01)
        # the first task waits for the second: that one runs on the new worker, after its warm-up
        again = pool.map(_pid_when_both_run, [(str(tmp_path / "b"),)] * 2)
    finally:
        pool.close()
    new = {p for p, _ in again} - pids
    assert len(new) == 1 and victim not in {p for p, _ in again}
    assert all(loaded for _, loaded in again)


class _KillsAWorker(Pendulum):
    """The pendulum, whose first extension in a worker process once the file ``arm`` exists kills
    that process (``marker`` then holds its pid): a death in the middle of a task."""

    def __init__(self, arm, marker, parent):
        super().__init__()
        self.arm, self.marker, self.parent = arm, marker, parent

    def wrap(self, d):
        if os.getpid() != self.parent and os.path.exists(self.arm):
            _kill_first_run(self.marker, 0.0)
        return super().wrap(d)


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The build of ARGS in which nothing died."""
    return build_whole(tmp_path_factory.mktemp("whole"))


def test_a_build_whose_worker_is_killed_mid_extension_grows_the_same_tree(whole, tmp_path, caplog):
    from lqrtree.planner import build_options
    from lqrtree.planner import build
    arm, marker = str(tmp_path / "arm"), str(tmp_path / "killed")
    sys_ = _KillsAWorker(arm, marker, os.getpid())
    opts = build_options(sys_, seed=5, max_iter=40, workers=2)       # as ARGS

    def progress(rep, streak, max_iter):
        if rep.nodes >= 3:
            open(arm, "a").close()

    tree, rep = build(sys_, opts, progress=progress)
    assert os.path.exists(marker), "no worker was killed"
    dead = int(open(marker).read())
    assert any(f"worker process {dead} ended unexpectedly (exit code -9) during a task" in r.getMessage()
               for r in caplog.records)
    want = json.loads((whole / "report.json").read_text())
    assert rep.converged and rep.nodes == want["nodes"] > 3
    for k in ("samples", "samples_inside", "samples_failed", "failure_reasons"):
        assert getattr(rep, k) == want[k], k
    tree.save(tmp_path / "killed.npz")
    assert_same_tree_file(tmp_path / "killed.npz", whole / "tree.npz")


def _busy_worker(build_pid, table):
    """A worker of the build at work on a task: a child of its forkserver (the build's child) that
    is running."""
    forkserver = [p for p, (pp, _, c) in table.items() if pp == build_pid and "forkserver" in c]
    return [p for p, (pp, state, _) in table.items() if pp in forkserver and state == "R"]


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the workers in /proc")
def test_a_cli_build_whose_worker_is_killed_finishes_with_the_same_tree(whole, tmp_path):
    out = tmp_path / "killed"
    victim, nodes_then, rc, err = build_killing_one(ARGS, out, os.environ, _busy_worker)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["converged"] and nodes_then < rep["nodes"]          # killed mid-build
    assert f"worker process {victim} ended" in err and "Traceback" not in err, err
    assert_same_tree_file(out / "tree.npz", whole / "tree.npz")


def test_a_build_stopped_with_draws_in_flight_resumes_to_the_tree_of_one_never_stopped(whole, tmp_path):
    # a Ctrl-C (or the time limit) after the third node's commit, with extensions in flight; the
    # kill -9 of the build resumes to this tree (tests/test_resume.py) from a periodic checkpoint,
    # whose state does name them
    from lqrtree.planner import build_options
    from lqrtree.planner import BuildState, build
    from lqrtree.stopping import StopCondition
    sys_ = Pendulum()
    opts = build_options(sys_, seed=5, max_iter=40, workers=2)       # as ARGS
    stop, saved = StopCondition.after(None), []

    def progress(rep, streak, max_iter):
        if rep.nodes >= 3:
            stop.interrupt.set()

    _, rep = build(sys_, opts, progress=progress, checkpoint=lambda t, r, s: saved.append((t.copy(), s)),
                   checkpoint_every_s=1e9, stop=stop)
    assert rep.interrupted and rep.nodes == 3
    tree, state = saved[-1]
    again, _ = build(sys_, opts, resume=(tree, BuildState.from_json(json.loads(json.dumps(state.to_json())))))
    again.save(tmp_path / "resumed.npz")
    assert_same_tree_file(tmp_path / "resumed.npz", whole / "tree.npz")
