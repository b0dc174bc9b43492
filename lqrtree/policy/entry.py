"""Entry by simulation: which funnel a state that no funnel holds should follow.

A state outside every funnel has no certificate; the plain policy follows the funnel of least
V/rho and hopes.  Here the policy rolls its candidates out on the model: its K nearest pieces,
each entered at its row of least V/rho and a little earlier and later, each run under the tree's
own controllers down its chain without re-look-ups.  It follows the first candidate whose rollout
enters the goal's funnel (the walker's gait basin, or a fixed point's funnel) without a fall; if
none does, the nearest.  The loop then stays on that
chain (no re-look-up), as its test rollout did, so that without noise it repeats it.

What this buys is a per-state check by simulation on the model, not a funnel: ``tree.contains``
and the in-funnel fraction are unchanged, and the choice is only as good as the model.  Why: the
walker's certified funnels hold ~1 % of its region while the tree's controllers recover far more
of it from states outside them (docs/walker.md, "Entry by simulation").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..closedloop.simulation import simulate
from ..closedloop.tracking import Tracker


@dataclass
class EntryOptions:
    """Settings of :func:`choose` (documented defaults)."""

    #: candidate pieces per state (the least V/rho row of each piece, nearest first; the count is
    #: measured in docs/walker.md, "Entry by simulation")
    candidates: int = 256
    #: each candidate is also tried entered this much earlier or later along its piece [s]
    #: (the row of least V/rho is not always the entry time that works)
    shifts_s: tuple = (-0.15, 0.15)
    #: the rollouts are checked for the goal's funnel this often [s]
    check_s: float = 0.25
    #: a candidate fails unless it is in the goal's funnel by its row's time to go plus this [s]
    slack_s: float = 4.0
    #: at most this many closed loops at once (memory: each chunk stores its states)
    batch: int = 8192
    #: candidates are rolled out in groups, nearest first, until one walks: this many pieces,
    #: then each group twice the last (0: all at once); most states that walk do so from one of
    #: their nearest few (docs/walker.md, "Entry by simulation")
    group: int = 8

    @classmethod
    def from_json(cls, d: dict) -> "EntryOptions":
        """The settings as a tree file or report.json holds them (lists for tuples)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def candidates(policy, X: np.ndarray, k: int, shifts_s=()) -> np.ndarray:
    """(B, k' (1 + len(shifts_s))) rows for each state: the row of least V/rho of each of its k'
    nearest pieces (k' = k, or the number of pieces with a funnel where the tree has fewer; by
    their least V/rho, ties to the earlier piece), each followed by the rows ``shifts_s`` seconds
    along its piece (clamped to the piece)."""
    fl = policy.fl
    rows = np.nonzero(policy.allowed)[0]
    piece = fl.piece[rows]
    starts = np.nonzero(np.r_[True, piece[1:] != piece[:-1]])[0]        # rows are piece by piece
    k = min(k, len(starts))
    out = np.empty((len(X), k), dtype=int)
    for a in range(0, len(X), 64):
        d = policy.sys.wrap(X[a:a + 64, None, :] - fl.x0[rows][None])
        ratio = np.einsum("bki,kij,bkj->bk", d, fl.form[rows], d) / fl.rho[rows]
        least = np.minimum.reduceat(ratio, starts, axis=1)
        at = np.where(ratio == np.repeat(least, np.diff(np.r_[starts, len(rows)]), axis=1), np.arange(len(rows)),
                      len(rows))
        first = np.minimum.reduceat(at, starts, axis=1)
        order = np.argsort(least, axis=1, kind="stable")[:, :k]
        out[a:a + 64] = rows[np.take_along_axis(first, order, axis=1)]
    if not len(shifts_s):
        return out
    p = fl.piece[out]
    lo, hi = fl.offsets[p], fl.offsets[p + 1] - 1
    moved = [np.clip(out + np.round(s / policy.h[p]).astype(int), lo, hi) for s in shifts_s]
    return np.stack([out] + moved, axis=2).reshape(len(X), -1)


def _in_goal(policy, t: float, X: np.ndarray) -> np.ndarray:
    """Loops on a goal piece and inside its funnel: a walker's basin at the cycle's time that
    fits the state best (a loop that walks into the gait a few ms off its clock is in the basin,
    and each strike resets that clock), a fixed point's funnel at the loop's own clock."""
    on = policy.goal_piece[policy.piece]
    if not policy.chain.pieces[0].stationary:
        out = np.zeros(len(X), dtype=bool)
        if on.any():
            out[on] = policy.chain.goal.holds(policy.sys, X[on], "basin")
        return out
    i0, i1, a, x0 = policy.nominal(t + policy.offset)
    d = policy.sys.wrap(X - x0)
    fl = policy.fl
    rho = (1 - a) * fl.rho[i0] + a * fl.rho[i1]
    return on & (np.einsum("bi,bij,bj->b", d, fl.form[i0], d) <= rho)


class EntryBySimulation:
    """The chooser a policy with entry by simulation hands its tracker
    (:meth:`lqrtree.closedloop.tracking.Tracker.enter_rows`): :func:`choose` with ``options``,
    its test rollouts under one tracker of the same chain without re-look-ups, made once."""

    def __init__(self, options: EntryOptions | None = None):
        self.options = options or EntryOptions()
        self._inner = None

    def rollout_tracker(self, policy) -> Tracker:
        if self._inner is None or self._inner.chain is not policy.chain or self._inner.fl is not policy.fl:
            self._inner = Tracker(policy.chain)
        return self._inner

    def choose(self, policy, X: np.ndarray, t: float):
        return choose(policy, X, t, self.options, self.rollout_tracker(policy))


def choose(policy, X: np.ndarray, t: float, options: EntryOptions | None = None, inner: Tracker | None = None):
    """Rows for states X at time t (none held by a funnel) and whether each was checked by a
    rollout into the goal: the candidates in groups, nearest first, until one walks (the first
    ``options.group`` pieces, then each group twice the last).  ``policy``: the tracker asking; its rollouts run under ``inner`` (a tracker
    of the same chain without re-look-ups; made here if not given)."""
    opt = options or EntryOptions()
    inner = Tracker(policy.chain) if inner is None else inner
    C = candidates(policy, X, opt.candidates, opt.shifts_s)
    rows = C[:, 0].copy()
    found = np.zeros(len(X), dtype=bool)
    width = C.shape[1] if opt.group <= 0 else opt.group * (1 + len(opt.shifts_s))
    todo, g = np.arange(len(X)), 0
    while g < C.shape[1]:
        ok, picked = _first_walker(policy, inner, X[todo], C[todo, g:g + width], t, opt)
        g, width = g + width, 2 * width
        found[todo[ok]] = True
        rows[todo[ok]] = picked[ok]
        todo = todo[~ok]
        if not len(todo):
            break
    return rows, found


def _first_walker(policy, inner: Tracker, X: np.ndarray, C: np.ndarray, t: float, opt: EntryOptions):
    """Whether some candidate row of C walks each state X into the goal, and which: the first to
    arrive (ties: the nearer candidate)."""
    sys, fl = policy.sys, policy.fl
    found = np.zeros(len(X), dtype=bool)
    rows = C[:, 0].copy()
    per = max(1, opt.batch // max(C.shape[1], 1))
    for a in range(0, len(X), per):
        Xa, Ca = X[a:a + per], C[a:a + per]
        k = Ca.shape[1]
        owner = np.repeat(np.arange(len(Xa)), k)
        rank = np.tile(np.arange(k), len(Xa))
        r = Ca.reshape(-1)
        x = np.repeat(Xa, k, axis=0)
        inner.reset(len(x))
        inner.piece = fl.piece[r].copy()
        inner.offset = inner.entry_clock(x, r) - t
        limit = fl.tgo[r] + opt.slack_s
        best = np.full(len(Xa), k)
        live = np.arange(len(x))
        now = t
        while len(live):
            roll = simulate(sys, inner, x, opt.check_s, sys.control_dt, t0=now)
            now += opt.check_s
            x = roll.x[:, -1]
            done = _in_goal(inner, now, x) & ~roll.fallen
            if done.any():
                np.minimum.at(best, owner[live[done]], rank[live[done]])
            settled = best[owner[live]] < k
            keep = ~done & ~roll.fallen & ~settled & (now - t < limit[live])
            live, x = live[keep], x[keep]
            inner.select(keep)
        ok = best < k
        found[a:a + per] = ok
        rows[a:a + per][ok] = Ca[ok, best[ok]]
    return found, rows
