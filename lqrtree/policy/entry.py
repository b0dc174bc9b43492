"""Entry by simulation: which funnel a state that no funnel holds should follow.

The policy rolls its candidates out on the model (its K nearest pieces, each entered at its row of
least V/rho and a little earlier and later, run under the tree's controllers down its chain without
re-look-ups, checked every ``check_s``) and follows the first found in the goal's funnel (gait basin,
fixed point's funnel) or, on a walker's certified tree, in a funnel of its piece that the tree claims
(:func:`on_own_piece`); else the nearest.  The loop keeps to that chain as its rollout did, and at the
same checks the policy enters it afresh into a funnel that claims it (Tracker._recheck), whose
certificate then promises the goal.  Not a funnel: ``tree.contains`` is unchanged (docs/walker.md)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..closedloop.simulation import simulate
from ..closedloop.tracking import Tracker


@dataclass
class EntryOptions:
    """Settings of :func:`choose` (documented defaults)."""

    #: candidate pieces per state (the least V/rho row of each, nearest first: docs/walker.md)
    candidates: int = 256
    #: each candidate is also tried entered this much earlier or later along its piece [s]
    shifts_s: tuple = (-0.15, 0.15)
    #: the rollouts are checked for a verdict this often [s]
    check_s: float = 0.25
    #: a candidate fails without a verdict by its row's time to go plus this [s]
    slack_s: float = 4.0
    #: at most this many closed loops at once (memory: each chunk stores its states)
    batch: int = 8192


def candidates(policy, X: np.ndarray, k: int, shifts_s=()) -> np.ndarray:
    """(B, k' (1 + len(shifts_s))) rows for each state: the row of least V/rho of each of its k'
    nearest pieces (k' = k, or the number of pieces with a funnel where the tree has fewer), each
    followed by the rows ``shifts_s`` seconds along its piece (clamped to the piece)."""
    fl = policy.fl
    rows = np.nonzero(policy.allowed)[0]
    piece = fl.piece[rows]
    k = min(k, len(np.unique(piece)))
    out = np.empty((len(X), k), dtype=int)
    for i, x in enumerate(X):
        d = policy.sys.wrap(x[None] - fl.x0[rows])
        ratio = np.einsum("ki,kij,kj->k", d, fl.form[rows], d) / fl.rho[rows]
        order = np.argsort(ratio, kind="stable")
        _, first = np.unique(piece[order], return_index=True)
        out[i] = rows[order[np.sort(first)][:k]]
    if not len(shifts_s):
        return out
    p = fl.piece[out]
    lo, hi = fl.offsets[p], fl.offsets[p + 1] - 1
    moved = [np.clip(out + np.round(s / policy.h[p]).astype(int), lo, hi) for s in shifts_s]
    return np.stack([out] + moved, axis=2).reshape(len(X), -1)


def on_own_piece(policy, X: np.ndarray, piece: np.ndarray) -> np.ndarray:
    """Whether a funnel slice of its own piece, at any of its rows, holds each loop's state."""
    fl, n = policy.fl, np.diff(policy.fl.offsets)[piece]
    s = np.repeat(np.arange(len(X)), n)
    r = np.repeat(fl.offsets[piece] - np.cumsum(n) + n, n) + np.arange(n.sum())
    d = policy.sys.wrap(X[s] - fl.x0[r])
    box = np.all(np.abs(d) <= fl.hw[r], axis=1) & (fl.rho[r] > 0)
    s, r, d = s[box], r[box], d[box]
    out = np.zeros(len(X), dtype=bool)
    out[s[np.einsum("bi,bij,bj->b", d, fl.form[r], d) <= fl.rho[r]]] = True
    return out


def _verdict(policy, inner: Tracker, funnels: bool, t: float, X: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """The ``alive`` loops of ``inner`` at time t off the goal's pieces in their piece's funnel (and
    Tracker.held: ``policy`` enters them there), or on one in its funnel (a walker's basin at the
    cycle's time that fits best: each strike resets the clock; a fixed point's at its own clock)."""
    on = inner.goal_piece[inner.piece] & alive
    out = np.zeros(len(X), dtype=bool)
    if funnels and (alive & ~on).any():
        i = np.nonzero(alive & ~on)[0]
        i = i[on_own_piece(policy, X[i], inner.piece[i])]
        out[i] = policy.held(X[i])[1] if len(i) else False
    if not inner.chain.pieces[0].stationary:
        out[on] |= inner.chain.goal.holds(inner.sys, X[on], "basin") if on.any() else False
        return out
    i0, i1, a, x0 = inner.nominal(t + inner.offset)
    d, fl = inner.sys.wrap(X - x0), inner.fl
    return out | on & (np.einsum("bi,bij,bj->b", d, fl.form[i0], d) <= (1 - a) * fl.rho[i0] + a * fl.rho[i1])


class EntryBySimulation:
    """The chooser a policy with entry by simulation hands its tracker (Tracker.enter_rows):
    :func:`choose`, its rollouts under one tracker made once; on a walker's tree not falsified,
    with verdicts at funnels (their pieces'), and the policy's recheck of its loops every ``recheck_s``."""

    recheck_s = np.inf

    def __init__(self, options: EntryOptions | None = None):
        self.options = options or EntryOptions()
        self._inner = None

    def rollout_tracker(self, policy) -> Tracker:
        if self._inner is None or self._inner.chain is not policy.chain or self._inner.fl is not policy.fl:
            self._inner = Tracker(policy.chain)
        return self._inner

    def choose(self, policy, X: np.ndarray, t: float):
        funnels = policy.hybrid and not policy.by_cost
        self.recheck_s = self.options.check_s if funnels else np.inf
        return choose(policy, X, t, self.options, self.rollout_tracker(policy), funnels)


def choose(policy, X: np.ndarray, t: float, options: EntryOptions | None = None, inner: Tracker | None = None,
           funnels: bool = False):
    """Rows for states X at time t (none held by a funnel) and whether each was checked by a
    rollout into the goal's funnel (``funnels``: or a funnel).  ``policy``: the tracker asking;
    its rollouts run under ``inner`` (a tracker of the same chain without re-look-ups)."""
    opt = options or EntryOptions()
    inner = Tracker(policy.chain) if inner is None else inner
    sys, fl = policy.sys, policy.fl
    C = candidates(policy, X, opt.candidates, opt.shifts_s)
    rows = C[:, 0].copy()
    found = np.zeros(len(X), dtype=bool)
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
            done = _verdict(policy, inner, funnels, now, x, ~roll.fallen)
            if done.any():
                np.minimum.at(best, owner[live[done]], rank[live[done]])
            settled = best[owner[live]] < k
            keep = ~done & ~roll.fallen & ~settled & (now - t < limit[live])
            live, x = live[keep], x[keep]
            inner.select(keep)
        ok = best < k
        found[a:a + per] = ok
        rows[a:a + per][ok] = Ca[ok, best[ok]]
    return rows, found
