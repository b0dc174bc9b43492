"""The tests, one folder per layer of the package (systems, trajopt, control, closedloop, funnels,
goal, planner, parallel, policy, files, cli) and one for the benchmarks' own code; the helpers
they share (drake_walker.py, killing.py) sit here."""
import os
import sys

import numpy as np
import pytest

from lqrtree.planner import build
from lqrtree.systems import Pendulum, get_system
from lqrtree.planner import build_options


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))      # drake_walker, killing

#: the modules that share the walker's goal (a session fixture)
_WALKER_MODULES = {"test_compass_gait_tree", "test_compass_gait_cycle", "test_same_trees",
                   "test_fitted_funnels", "test_entry"}


def pytest_collection_modifyitems(config, items):
    """Under ``make test`` (pytest-xdist, ``--dist loadgroup``) each module runs whole in one test
    process, so its module fixtures are made once, and the walker's modules in the same one, so
    that its goal is too."""
    for item in items:
        mod = item.module.__name__.rsplit(".", 1)[-1]
        item.add_marker(pytest.mark.xdist_group("walker" if mod in _WALKER_MODULES else mod))


@pytest.fixture(scope="session")
def pendulum():
    return Pendulum()


@pytest.fixture(scope="session")
def small_pendulum_tree(tmp_path_factory):
    """A quickly grown pendulum tree (short MAXITER), shared by the policy, file and CLI tests."""
    sys_ = Pendulum()
    opts = build_options(sys_, max_iter=40, seed=3)
    tree, rep = build(sys_, opts)
    d = tmp_path_factory.mktemp("pend_tree")
    tree.save(os.path.join(d, "tree.npz"))
    return tree, rep, str(d)


@pytest.fixture(scope="session")
def walker_goal():
    """The walker's goal (gait, funnel shape, certified core and basin): about a minute of work,
    so made once per test process and shared by the walker's modules."""
    from lqrtree.goal.certify import goal_cycle
    return goal_cycle(get_system("compass-gait"), seed=0)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
