"""Options are checked where they are made: a typo is an error naming the choices, never a
string that falls through to a default (issue 21)."""
import subprocess
import sys

import pytest

from lqrtree.funnels.options import SosOptions, VerifierOptions
from lqrtree.goal.gait import GaitOptions
from lqrtree.planner import BuildOptions, GoalEnd, WalkerOptions, build_options
from lqrtree.systems import get_system
from lqrtree.trajopt import CollocationOptions


@pytest.mark.parametrize("make, words", [
    (lambda: WalkerOptions(goal_end="phaze"), "unknown goal_end 'phaze' (choose from point, phase)"),
    (lambda: WalkerOptions(goal_funnel="clock"), "unknown goal_funnel 'clock' (choose from time, sections, fitted, transverse)"),
    (lambda: WalkerOptions(rollouts="parents"), "unknown walker rollouts 'parents'"),
    (lambda: WalkerOptions(max_strikes=3), "max_strikes must be 1 or 2"),
    (lambda: BuildOptions(verifier="lyapunov"), "unknown verifier 'lyapunov'"),
    (lambda: BuildOptions(jump="saltaton"), "unknown jump 'saltaton'"),
    (lambda: BuildOptions(workers=0), "workers must be at least 1"),
    (lambda: VerifierOptions(sos={"saturation": "clip"}), "sos saturation must be one of regions, slab"),
    (lambda: SosOptions(solver="gurobi"), "sos solver must be one of"),
    (lambda: CollocationOptions(solver="knitro"), "unknown collocation solver 'knitro'"),
    (lambda: GaitOptions(jump="reste"), "unknown jump 'reste'"),
])
def test_a_bad_option_is_an_error_where_it_is_made(make, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        make()


def test_walker_options_are_the_walkers_own():
    w, p = get_system("compass-gait"), get_system("pendulum")
    opts = build_options(w, goal_end="phase", max_strikes=2, walker_rollouts="goal")
    assert opts.walker == WalkerOptions(goal_end=GoalEnd.PHASE, max_strikes=2, rollouts="goal")
    assert opts.to_json()["walker"]["goal_end"] == "phase"
    with pytest.raises(ValueError, match="goal_end is for limit-cycle goals; pendulum has a fixed point"):
        build_options(p, goal_end="phase")
    with pytest.raises(TypeError, match="unknown build option 'max_iters'"):
        build_options(p, max_iters=3)


@pytest.mark.parametrize("args, words", [
    (["build", "pendulum", "--goal-end", "phase"], "error: --goal-end is for limit-cycle goals"),
    (["build", "compass-gait", "--max-strikes", "3"], "error: --max-strikes must be 1 or 2, got 3"),
])
def test_the_command_line_says_which_flag(tmp_path, args, words):
    res = subprocess.run([sys.executable, "-m", "lqrtree", *args, "--out", str(tmp_path / "o"), "--quiet"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith(words) and len(res.stderr.splitlines()) == 1, res.stderr
