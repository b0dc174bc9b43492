"""benchmarks/ceiling.py: its states are evaluate's, and its core runs on two states (a few seconds:
the gait without its certified funnels, which take a minute)."""
import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "benchmarks"))
import ceiling  # noqa: E402

from lqrtree import evaluation  # noqa: E402
from lqrtree.funnels.basin import basin_shape
from lqrtree.goal.riccati import cycle_shape, periodic_tvlqr
from lqrtree.goal import CycleGoal
from lqrtree.tree import Tree
from lqrtree.goal.gait import find_limit_cycle  # noqa: E402
from lqrtree.systems.compass_gait import CompassGait  # noqa: E402


@pytest.fixture(scope="module")
def walker():
    return CompassGait()


def test_the_states_are_those_evaluate_draws(walker, monkeypatch):
    assert ceiling.region_states is evaluation.region_states
    seen = []

    class Drawn(Exception):
        pass

    def record(system, samples, seed):
        seen.append((system, samples, seed))
        raise Drawn
    monkeypatch.setattr(evaluation, "region_states", record)
    with pytest.raises(Drawn):
        evaluation.evaluate(SimpleNamespace(system=walker, contains=lambda x: False), 7, 3)
    assert seen == [(walker, 7, 3)]
    # and the draw is evaluate's own stream, not the build's
    monkeypatch.undo()
    X = evaluation.region_states(walker, 7, 3)
    assert not np.allclose(X, walker.sample_states(walker.eval_region, np.random.default_rng(3), 7))


def test_core_plans_and_rolls_out_two_states(walker):
    sol, _ = periodic_tvlqr(walker, find_limit_cycle(walker))
    core = (cycle_shape(walker, sol, jump="resync").S, 0.006)
    goal = Tree(walker, goal=CycleGoal(basin_shape(walker, sol), np.full(len(sol.t), 0.01), core))
    X = ceiling.region_states(walker, 6, 0)[3:5]      # two states with a trajectory a step ahead
    res = ceiling.ceiling(goal, X, leads=(0.9,), time_limit=20.0)
    for row in res["states"]:
        assert row["feasible"] and row["strikes"] == 1 and row["trajectories"] == 1
        assert isinstance(row["success"], bool) and "rollout_ok" in row["tries"][0]
    assert not ceiling.goal_only(goal).pieces[0].stationary
