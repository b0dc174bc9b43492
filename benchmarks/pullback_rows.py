"""An experiment (issue 22): the goal's rows' funnels as ellipsoids pulled back from the gait's
certified post-impact set E_0, their levels certified by rollouts; the share of evaluate's region
states they hold (benchmarks/results/pullback_rows.json: 0.000, against 0.042 for E_0's exact
preimage, lqrtree.goal.sections; the rows' sets are thin and the preimage is curved).

A walker's closed loop, followed from a row of the tree down its chain to the gait and on, brings
a state's deviation at that row to a post-impact deviation on the guard section one or two goal
strikes later.  Linearised (central differences of the sampled closed loop itself, region units),
that map is M_r: R^n -> R^(n-1), and the ellipsoid {xi : xi' M_r' Q M_r xi <= 1} is what the
linear loop takes into E_0 = {eta' Q eta <= 1} (degree 2).  Its long axes are the directions the
loop squashes (a step takes most deviations onto one slow direction: the row's set is large
there), its short ones those that the step stretches; the map forgets shifts along the flow (the
policy's entry clock absorbs them), so the form adds a bound there, a few grid steps, and a
region-sized bound everywhere (``PullbackOptions``).  Each row's level is then certified on the
true sampled closed loop: fresh states on the boundary and inside the row's ellipsoid, started as
the policy starts them (at that row, the clock refined along the flow), must bring a post-impact
state into E_0 within ``strikes`` goal strikes without a fall; a ladder of levels, then a
confirmation draw at the level found (a scenario bound, :func:`scenario_epsilon`).

Why not the TVLQR's cost-to-go S: it is a needle around this gait (conditioned 4e9: the stance
angle is nearly uncontrollable through the hip), and V = x'Sx can only fall where the closed loop
contracts in S's metric, which within a step it does not (docs/walker.md, "The gait's certified
set").  The pullback asks only what the certificate needs: to land in E_0.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import git_rev, machine, write_json  # noqa: E402

from lqrtree.closedloop.chain import Chain  # noqa: E402
from lqrtree.closedloop.tracking import Tracker  # noqa: E402
from lqrtree.evaluation import region_states  # noqa: E402
from lqrtree.funnels.geometry import unit_directions  # noqa: E402
from lqrtree.funnels.poincare import PostImpactSet, post_impact_set  # noqa: E402
from lqrtree.goal.certify import goal_cycle  # noqa: E402
from lqrtree.systems import get_system  # noqa: E402


@dataclass
class PullbackOptions:
    """How the rows' funnels are made (documented defaults)."""

    #: goal strikes within which a state must bring a post-impact state into E_0
    strikes: int = 2
    #: central differences' step [region units]
    eps: float = 1e-3
    #: the funnel reaches this many grid steps along the flow (the entry clock's reach)
    flow_steps: float = 2.0
    #: and no farther than this in any direction [region units]
    radius: float = 3.0
    #: the ladder of levels tried (the linear loop's set is level 1)
    levels: tuple = tuple(np.round(np.geomspace(0.01, 1.5, 12), 5))
    #: test states per rung and row (2/3 on the boundary, 1/3 inside)
    samples: int = 18
    #: confirmation states per row at the level found; a failure takes the level a rung down
    confirm: int = 36
    confirm_rounds: int = 2
    #: scenario bound's confidence (per row)
    beta: float = 1e-3


def scenario_epsilon(n: int, beta: float) -> float:
    """When all n i.i.d. draws from a fixed set pass, the mass of its failing states is at most
    ln(1/beta)/n with confidence 1 - beta ((1 - eps)^n <= beta; Cunis, arXiv 2306.02832, in its
    simplest form: a set fixed before the draw)."""
    return float(np.log(1 / beta) / max(n, 1))


@dataclass
class Reach:
    """Rollouts from rows of a chain onto its goal's post-impact set E_0."""

    chain: object                   #: the chain the loops follow (a tree, or a branch's chain)
    target: PostImpactSet
    strikes: int = 2
    _tracker: Tracker | None = field(default=None, repr=False)

    @property
    def tracker(self) -> Tracker:
        if self._tracker is None:
            self._tracker = Tracker(self.chain)
        return self._tracker

    def post_impact(self, X: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The post-impact states after each of the goal's next ``strikes`` strikes of loops
        started at flat ``rows`` (the clock refined along the flow, as the policy starts them):
        (P (strikes, B, n), ok (strikes, B)); a loop that falls, stalls or leaves the goal's
        strikes is not ok from there on."""
        sys = self.chain.system
        cs = self.target.section
        tr, fl = self.tracker, self.chain.flat()
        X = np.atleast_2d(np.asarray(X, float))
        B = len(X)
        rows = np.broadcast_to(rows, (B,))
        tr.reset(B)
        tr.piece = fl.piece[rows].copy()
        tr.offset = tr.entry_clock(X, rows)
        on_goal = tr.goal_piece[tr.piece]
        clock = tr.offset.copy()
        x = X.copy()
        ok = np.ones(B, bool)
        far = ~on_goal
        if far.any():                   # down the chain to the goal first (one rollout)
            tgo = float(np.max(fl.tgo[rows[far]]))
            roll = tr.run(X[far], rows[far], tgo + 0.05, refine=True)
            tr_clock = roll.t[-1] + tr.offset
            arrived = tr.goal_piece[tr.piece] & ~roll.fallen
            idx = np.nonzero(far)[0]
            x[idx] = roll.x[:, -1]
            clock[idx] = tr_clock
            ok[idx] = arrived
        P = np.full((self.strikes, B, sys.n), np.nan)
        okk = np.zeros((self.strikes, B), bool)
        for s in range(self.strikes):
            live = np.nonzero(ok)[0]
            if not len(live):
                break
            pre, struck, _ = cs.walk(x[live], clock[live])
            post = np.full((len(live), sys.n), np.nan)
            post[struck] = sys.reset(pre[struck])
            P[s, live] = post
            okk[s, live] = struck
            ok[live] = struck
            x[live[struck]], clock[live] = post[struck], 0.0
        return P, okk

    def reaches(self, X: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Whether loops started at flat ``rows`` bring a post-impact state into E_0 within the
        goal's next ``strikes`` strikes (and are real, gait-like strikes on the way)."""
        P, ok = self.post_impact(X, rows)
        hit = np.zeros(P.shape[1], bool)
        for s in range(self.strikes):
            hit |= ok[s] & self.target.contains(P[s])
        return hit


def pullback_forms(reach: Reach, rows: np.ndarray, opts: PullbackOptions) -> np.ndarray:
    """(len(rows), n, n) forms in state coordinates: D^-1 (M' Q M + along-flow and radius
    bounds) D^-1 at each flat row (the module's docstring)."""
    sys = reach.chain.system
    fl = reach.chain.flat()
    cs = reach.target.section
    D, n = cs.D, sys.n
    Q = reach.target.level_set.Q
    if reach.target.level_set.degree != 2:
        Q = Q[:n - 1, :n - 1]               # the level set's quadratic part
    E = opts.eps * np.eye(n)
    dirs = np.concatenate([E, -E])          # (2n, n): +e_i then -e_i
    X = (fl.x0[rows][:, None, :] + dirs[None] * D).reshape(-1, n)
    R = np.repeat(rows, 2 * n)
    P, ok = reach.post_impact(X, R)
    eta = cs.coords(P[reach.strikes - 1]).reshape(len(rows), 2 * n, n - 1)
    good = ok[reach.strikes - 1].reshape(len(rows), 2 * n).all(axis=1)
    M = np.swapaxes((eta[:, :n] - eta[:, n:]) / (2 * opts.eps), 1, 2)          # (R, n-1, n)
    M = np.where(good[:, None, None], M, 0.0)
    F = np.swapaxes(M, 1, 2) @ Q @ M
    flow = fl.xd0[rows] / D
    h = np.diff(fl.t)[np.minimum(rows, len(fl.t) - 2)]
    reach_len = np.maximum(np.linalg.norm(flow, axis=1) * opts.flow_steps * np.abs(h), 1e-6)
    u = flow / np.linalg.norm(flow, axis=1, keepdims=True)
    F = F + (u[:, :, None] * u[:, None, :]) / reach_len[:, None, None] ** 2 + np.eye(n) / opts.radius ** 2
    Dinv = 1.0 / D
    return Dinv[None, :, None] * F * Dinv[None, None, :]


def certify_levels(reach: Reach, rows: np.ndarray, forms: np.ndarray, rng: np.random.Generator,
                   opts: PullbackOptions) -> tuple[np.ndarray, dict]:
    """The level of each row's funnel {d' F_r d <= rho_r}: the highest rung of ``opts.levels``
    below the first rung at which a test state fails, then confirmed on fresh states (a failure
    takes it one rung down, at most ``confirm_rounds`` times; 0 when none is left).  Returns
    (rho per row, report with the scenario bound of the confirmation draws)."""
    sys = reach.chain.system
    fl = reach.chain.flat()
    n = sys.n
    levels = np.asarray(opts.levels, float)
    L = np.linalg.cholesky(np.linalg.inv(forms))            # F^-1 = L L': boundary points L z

    def draws(k, per):
        """``per`` states of row k's set at each level of ``levels[k]`` (2/3 on its boundary)."""
        z = unit_directions(n, per, rng)[2 * n:]
        scale = np.where(np.arange(per) < (2 * per) // 3, 1.0, rng.uniform(size=per) ** (1 / n))
        return z * scale[:, None]

    # the ladder: every row, every rung, in one batch
    Z = np.stack([draws(k, opts.samples) for k in range(len(rows))])          # (R, s, n)
    X = fl.x0[rows][:, None, None, :] + np.sqrt(levels)[None, :, None, None] * np.einsum(
        "rij,rsj->rsi", L, Z)[:, None]                                          # (R, J, s, n)
    X = X.reshape(-1, n)
    Rw = np.repeat(rows, len(levels) * opts.samples)
    adm = sys.admissible(X)
    ok = np.ones(len(X), bool)
    ok[adm] = reach.reaches(X[adm], Rw[adm])
    grid = ok.reshape(len(rows), len(levels), opts.samples).all(axis=2)       # (R, J)
    top = np.where(grid.all(axis=1), len(levels), np.argmax(~grid, axis=1))   # first failing rung
    confirmed = np.zeros(len(rows), int)
    for _ in range(opts.confirm_rounds + 1):
        todo = np.nonzero(top > 0)[0]
        todo = todo[confirmed[todo] == 0]
        if not len(todo):
            break
        Zc = np.stack([draws(k, opts.confirm) for k in todo])
        lv = levels[top[todo] - 1]
        Xc = (fl.x0[rows[todo]][:, None, :] + np.sqrt(lv)[:, None, None]
              * np.einsum("rij,rsj->rsi", L[todo], Zc)).reshape(-1, n)
        Rc = np.repeat(rows[todo], opts.confirm)
        adm = sys.admissible(Xc)
        okc = np.ones(len(Xc), bool)
        okc[adm] = reach.reaches(Xc[adm], Rc[adm])
        passed = okc.reshape(len(todo), opts.confirm).all(axis=1)
        confirmed[todo[passed]] = opts.confirm
        top[todo[~passed]] -= 1
    rho = np.where((top > 0) & (confirmed > 0), levels[np.maximum(top - 1, 0)], 0.0)
    rep = {"rows": int(len(rows)), "certified_rows": int((rho > 0).sum()),
           "level_median": float(np.median(rho)), "confirm_states_per_row": opts.confirm,
           "epsilon_per_row": scenario_epsilon(opts.confirm, opts.beta), "beta": opts.beta,
           "strikes": reach.strikes}
    return rho, rep


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strikes", type=int, default=2)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--json", default="pullback_rows_run.json")
    a = ap.parse_args()
    sys_ = get_system("compass-gait")
    goal = goal_cycle(sys_, seed=0)
    chain = Chain(sys_, goal.pieces(), goal)
    E0 = post_impact_set(Chain(sys_, goal.pieces()), seed=0)
    opts = PullbackOptions(strikes=a.strikes)
    reach = Reach(chain, E0, a.strikes)
    fl = chain.flat()
    rows = np.arange(len(fl.t) - 1)
    F = pullback_forms(reach, rows, opts)
    rho, rep = certify_levels(reach, rows, F, np.random.default_rng(1), opts)
    X = region_states(sys_, a.samples, 0)
    d = X[:, None, :] - fl.x0[rows][None]
    held = sys_.admissible(X) & (np.einsum("bki,kij,bkj->bk", d, F, d) <= rho[None]).any(axis=1)
    out = {"commit": git_rev(), "machine": machine(), "levels": rep, "share_held_by_goal_rows": float(held.mean())}
    print(out)
    write_json(a.json, out)


if __name__ == "__main__":
    main()
