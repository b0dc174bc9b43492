"""The stop condition is a value passed in: it crosses into worker processes with its deadline, and
every solve there ends at it; the planner keeps no stop state of its own."""
import pickle
import threading
import time

import numpy as np
import pytest

from lqrtree import planner
from lqrtree.parallel import make_executor
from lqrtree.planner import build, extend, goal_tree, snapshot
from lqrtree.stopping import NEVER, StopCondition, Stopped
from lqrtree.systems import get_system
from lqrtree.funnels.options import VerifierOptions
from lqrtree.funnels.sampling import sampling_rho
from lqrtree.planner import build_options


def test_a_pickled_stop_condition_keeps_its_deadline_not_the_parents_flag():
    stop = StopCondition.after(60)
    stop.interrupt.set()
    assert stop() and stop.interrupted
    copy = pickle.loads(pickle.dumps(stop))
    assert copy.deadline == stop.deadline and copy.interrupt is None and not copy()
    assert StopCondition(time.time() - 1)() and not NEVER()
    # the planner holds no stop state: no flag, and only conditions that can never change
    import importlib
    import pkgutil
    for info in pkgutil.iter_modules(planner.__path__):
        module = importlib.import_module(f"lqrtree.planner.{info.name}")
        for name, v in vars(module).items():
            assert not isinstance(v, threading.Event), name
            assert not isinstance(v, StopCondition) or (v.interrupt is None and v.deadline == float("inf")), name


@pytest.fixture(scope="module")
def cart_pole_goal():
    sys_ = get_system("cart-pole")
    opts = build_options(sys_, seed=0)
    return sys_, opts, goal_tree(sys_, opts, np.random.default_rng(0))


def test_an_extension_in_a_worker_ends_at_the_deadline_passed_in(cart_pole_goal):
    sys_, opts, tree = cart_pole_goal
    snap = snapshot(tree)
    x_s = np.array([0.5, 0.3, 0.0, 0.0])                 # hanging down: a swing-up to plan
    ok = extend(sys_, snap, x_s, [0, 1], opts)
    assert ok.success and ok.timings["trajopt"] > 0.05
    pool = make_executor(2)
    try:
        past = StopCondition(time.time() - 1.0)
        res = pool.map(extend, [(sys_, snap, x_s, [0, k], opts, past) for k in (1, 2)])
    finally:
        pool.close()
    for ext in res:
        assert not ext.success and "stopped" in ext.reason
        assert ext.timings["trajopt"] < ok.timings["trajopt"]


def test_the_verifiers_end_at_the_stop_condition(cart_pole_goal):
    sys_, opts, tree = cart_pole_goal
    snap = snapshot(tree)
    ext = extend(sys_, snap, np.array([0.5, 0.3, 0.0, 0.0]), [0, 1], opts)
    with pytest.raises(Stopped):
        sampling_rho(sys_, ext.sols[0], float(ext.rhos[0][-1]), VerifierOptions(),
                     np.random.default_rng(0), StopCondition(time.time() - 1.0))


def test_two_builds_in_one_process_do_not_share_a_stop(cart_pole_goal):
    sys_, opts, tree = cart_pole_goal
    pend = get_system("pendulum")
    stopped, rep = build(pend, build_options(pend, seed=5, max_iter=40), stop=StopCondition(time.time() - 1.0))
    assert rep.samples == 0 and not rep.converged
    # the next build in the process is not stopped by the last one's condition
    _, rep = build(pend, build_options(pend, seed=5, max_iter=40))
    assert rep.converged and rep.nodes > 1
