"""A walker's branch funnel certified by rollouts to the goal (falsification, Reist & Tedrake 2010,
with the paper's end condition: the forward simulation F(x, t) ends in the goal's set).

A branch's funnel is {x : V(x, t) <= rho} along the branch (V its TVLQR cost-to-go, one level for
the whole branch).  The level is the largest of a geometric ladder at which every test state
succeeds: K test states per rung, each on the boundary of the funnel's slice at a random row of
the branch, run on the true hybrid dynamics under the policy that follows the branch, then its
parent's chain, then the gait's controller (no re-look-up on the way), judged by the evaluation's
success test (10 steps, the last five gait-like, in the certified core at the end).  All rungs
are run in one batch.  Why: a Lyapunov certificate must end inside the parent's funnel slice,
and the gait's time-indexed slices are thin along the flow (docs/walker.md), so every branch
inherits levels of ~1e-3 while its closed loop recovers states at V ~ 1 (docs/transverse.md).

The claim is statistical (falsification): states inside such a funnel that fail are possible,
and ``lqrtree evaluate --inside`` measures how often.  The policy keeps a closed loop that
entered such a funnel on its branch's chain, as the test rollouts did.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..closedloop.tracking import Tracker
from .geometry import boundary_points


@dataclass
class RolloutOptions:
    """The ladder and the test states of :func:`goal_rollout_level`."""

    #: test states per rung
    samples: int = 16
    #: then fresh states at the level found (a third inside, the rest on its boundary); any
    #: failure takes the level one rung down and draws again, up to ``confirm_rounds`` times
    confirm: int = 48
    confirm_rounds: int = 2
    #: the ladder of levels tried (V units of the branch's TVLQR cost-to-go)
    levels: tuple = tuple(np.geomspace(2e-3, 2.0, 10).round(6))


def _draw(rng: np.random.Generator, rows: np.ndarray, k: int, n: int):
    """k random rows of the branch, each with a random unit direction."""
    r = rows[rng.integers(len(rows), size=k)]
    d = rng.standard_normal((k, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return r, d


def _on_boundary(S: np.ndarray, level: float, dirs: np.ndarray) -> np.ndarray:
    """Row i's boundary point along direction i: funnel.boundary_points pairs every form with
    every direction, so take its diagonal."""
    k = np.arange(len(dirs))
    return boundary_points(S, level, dirs)[k, k]


def goal_rollout_level(tree, sols, target: int, rng: np.random.Generator,
                       options: RolloutOptions | None = None) -> tuple[float, dict]:
    """The branch's level (0: none — the nominal itself fails, or no rung survives the
    confirmation) and what the test saw.  ``tree``:
    the tree the branch hangs from (its snapshot), ``sols``: the branch's TVLQR pieces ending at
    flat row ``target``."""
    opt = options or RolloutOptions()
    sys = tree.system
    sub, t_row = tree.down_from(target)
    first = sum(len(p.sol.t) for p in sub.pieces)
    sub.add_node(list(sols), [np.ones(len(s.t)) for s in sols], t_row, impacts=[True] * (len(sols) - 1))
    fl = sub.flat()
    rows = np.arange(first, len(fl.t))
    levels = np.asarray(opt.levels, float)
    K, J = opt.samples, len(levels)
    r, d = _draw(rng, rows, K, sys.n)
    X = [fl.x0[first][None]]                      # the nominal itself first
    R = [np.array([first])]
    for lv in levels:
        X.append(fl.x0[r] + _on_boundary(fl.S[r], lv, d))
        R.append(r)
    ok = succeeds(sub, np.concatenate(X), np.concatenate(R))
    if not ok[0]:
        return 0.0, {"nominal": False}
    grid = ok[1:].reshape(J, K)
    # per test direction, the first rung that fails; the level is the rung below the lowest
    top = int(np.where(grid.all(axis=0), J, np.argmax(~grid, axis=0)).min())
    failed = int((~grid).sum())
    for _ in range(opt.confirm_rounds + 1):
        if top == 0:
            break
        lv = float(levels[top - 1])
        r, d = _draw(rng, rows, opt.confirm, sys.n)
        scale = np.where(np.arange(opt.confirm) < opt.confirm // 3, rng.uniform(0, 1, opt.confirm) ** (1 / sys.n), 1.0)
        Xc = fl.x0[r] + _on_boundary(fl.S[r], lv, d * scale[:, None])
        good = succeeds(sub, Xc, r)
        failed += int((~good).sum())
        if good.all():
            return lv, {"nominal": True, "rung": top, "failed": failed}
        top -= 1
    return 0.0, {"nominal": True, "rung": 0, "failed": failed}


def succeeds(sub, X: np.ndarray, rows: np.ndarray, refine: bool = False) -> np.ndarray:
    """Each state, started on its row of ``sub`` (``refine``: its clock refined along the flow, as
    the policy enters it there) and run under its tracking law without re-look-ups, passes the
    evaluation's success test (states below the ground pass: no funnel claims them)."""
    sys = sub.system
    roll = Tracker(sub).run(X, rows, sub.horizon(), refine=refine)
    return sub.goal.success(sys, roll) | ~sys.admissible(X)
