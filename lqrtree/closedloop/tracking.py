"""The tracking law: closed loops that follow a chain's pieces by their TVLQR, hand over from piece
to piece, see impacts in their own state stream, and look up a funnel that holds them.

:class:`Tracker` runs any number of independent closed loops at once.  Each loop has a piece and
a clock offset (its time on the piece is t + offset).  A call, given (t, X):

1. hybrid systems: an impact seen between the last sample and this one (the legs swapped) hands
   an expected one over to the post-impact piece with the clock restarted at its estimated
   instant (:meth:`Tracker._resync`), and sends an unexpected one to the look-up;
2. loops with no piece yet look one up (:meth:`Tracker.enter_rows`: inside a funnel with the
   least time to go, else the least V/rho; a ``chooser`` may decide for states in no funnel);
3. loops past the end of their piece hand over to the next (several times if need be);
4. u = sat(u0(tau) - K(tau) wrap(x - x0(tau))), the nominal cubic-Hermite between grid rows and
   extended along its end velocity beyond a piece's ends; hybrid systems feed the nominal input
   forward half a sample (the zero-order hold's lag);
5. with ``relookup``, a loop pushed out of its funnel (V > (1 + margin) rho) looks again, at most
   every ``relookup_period_s``, and switches to a funnel that holds it.

This numpy class is the law's reference: the oracle the compiled implementation
(:func:`lqrtree.kernels.policy.law`, chosen per tracker by :mod:`lqrtree.closedloop.fast`) is tested
against, and the law where numba is off or a system replaces a derived method.
"""
from __future__ import annotations

import numpy as np

from ..trajectory import hermite_rows
from .fast import CompiledPaths
from .simulation import Rollout, simulate


class Tracker:
    """The tracking law over B closed loops on a chain (a tree, or a verifier's few pieces)."""

    #: a closed loop leaves the funnel it follows only once V > (1 + margin) * rho there: short
    #: excursions past a boundary (integration, interpolation) do not make it hop between funnels
    relookup_margin: float = 1.0
    #: shortest time between two look-ups of one closed loop that is outside its funnel [s]
    relookup_period_s: float = 0.02
    #: hybrid systems: feed forward the nominal input this fraction of a sample interval ahead
    feedforward_lead: float = 0.5

    def __init__(self, chain, root_only: bool = False, relookup: bool = False,
                 relookup_margin: float | None = None, chooser=None):
        self.relookup = relookup
        if relookup_margin is not None:
            self.relookup_margin = relookup_margin
        self.chain = chain
        self.sys = sys = chain.system
        self.fl = fl = chain.flat()
        pieces = chain.pieces
        self.t0 = np.array([p.sol.t[0] for p in pieces])
        self.tf = np.array([p.sol.t[-1] for p in pieces])
        self.G = np.diff(fl.offsets)
        self.h = np.where(self.G > 1, (self.tf - self.t0) / np.maximum(self.G - 1, 1), 1.0)
        self.next_piece = np.array([p.next_piece for p in pieces])
        self.next_t = np.array([pieces[p.next_piece].sol.t[p.next_index] if p.next_piece >= 0 else 0.0
                                for p in pieces])
        self.stationary = np.array([p.stationary for p in pieces])
        # pieces that end in an impact hand over when the impact is seen, not on the clock
        self.impact = np.array([p.impact for p in pieces])
        self.hybrid = bool(sys.hybrid)
        self.goal_piece = np.array([p.node == 0 for p in pieces])
        goal_rows = self.goal_piece[fl.piece]
        self.allowed = (goal_rows if root_only else True) & (fl.rho > 0)
        # which holding funnel a state follows: the least time to go (verified funnels), or the
        # least cost-to-go V (funnels that start large and are falsified: with time to go, the
        # largest ones would take every state, whatever their distance)
        self.by_cost = chain.by_cost
        # a loop on a limit cycle's own piece stays on it: the cycle's basin is certified by
        # rollouts that never switch (states leave the region-shaped basin for a while on their
        # way into the core), and switching from it to branches hurt (docs/walker.md)
        self.stay = np.ascontiguousarray([p.node == 0 and not p.stationary for p in pieces], dtype=bool)
        #: branch funnels certified by rollouts that follow the branch's chain to the goal
        #: (lqrtree.funnels.fitted.succeeds): a loop that enters such a funnel stays on its chain, as
        #: the test rollouts did, instead of looking up again when it leaves the ellipsoids
        self.commit = chain.commit
        #: how states that no funnel holds choose their funnel (None: the nearest, least V/rho)
        self.chooser = chooser
        self.piece = np.zeros(0, dtype=int)
        self.offset = np.zeros(0)
        self.fast = CompiledPaths(self)

    # ---- state --------------------------------------------------------------------------
    _STATE = ("piece", "offset", "x_prev", "t_prev", "u_prev", "last_lookup", "committed", "chosen")

    def reset(self, batch: int = 1) -> None:
        self.piece = np.full(batch, -1)
        self.offset = np.zeros(batch)
        self.x_prev = np.full((batch, self.sys.n), np.nan)
        self.t_prev = np.zeros(batch)
        self.u_prev = np.zeros((batch, self.sys.m))
        self.last_lookup = np.full(batch, -np.inf)
        self.committed = np.zeros(batch, dtype=bool)
        self.chosen = np.zeros(batch, dtype=bool)

    def select(self, keep: np.ndarray) -> None:
        """Keep only the closed loops ``keep`` (a mask or indices), in that order."""
        for name in self._STATE:
            setattr(self, name, getattr(self, name)[keep])

    def start_at(self, rows: np.ndarray, t: float = 0.0) -> None:
        """Start each closed loop on the given flat rows (instead of looking the state up)."""
        self.piece = self.fl.piece[rows].copy()
        self.offset = self.fl.t[rows] - t

    def run(self, X: np.ndarray, rows: np.ndarray, duration: float, dt: float | None = None,
            t0: float = 0.0, refine: bool = False) -> Rollout:
        """Closed loops from states X, each started on its flat row (its clock at the row's time
        at t0; with ``refine``, as the policy enters a state there: refined along the flow), run
        without noise for ``duration`` in steps of ``dt`` (default the system's control sample
        time): how every verifier tests a chain by rollouts."""
        self.reset(len(X))
        self.start_at(rows, t0)
        if refine:
            self.offset = self.entry_clock(np.atleast_2d(X), rows) - t0
        return simulate(self.sys, self, X, duration, self.sys.control_dt if dt is None else dt, t0=t0)

    # ---- look-up ------------------------------------------------------------------------
    def lookup(self, X: np.ndarray) -> np.ndarray:
        """Best flat row per state: inside a funnel with the least time to go (ties: deepest
        inside) or, for chains that look up by cost, the least V; states in no funnel get the row
        with the smallest V / rho."""
        fl, allowed = self.fl, self.allowed
        if len(X) == 1 and self.fast.row is not None:
            return np.array([self.fast.row(X[0])])        # the same choice, compiled
        rows = np.nonzero(allowed)[0]
        out = np.empty(len(X), dtype=int)
        chunk = max(1, 2_000_000 // max(len(rows), 1))
        for a in range(0, len(X), chunk):
            Xc = X[a:a + chunk]
            d = self.sys.wrap(Xc[:, None, :] - fl.x0[rows][None])
            v = np.einsum("bki,kij,bkj->bk", d, fl.form[rows], d)
            ratio = v / fl.rho[rows]
            inside = ratio <= 1.0
            key = v if self.by_cost else fl.tgo[rows][None] + 1e-3 * ratio
            score = np.where(inside, key, np.inf)
            best_in = np.argmin(score, axis=1)
            best_out = np.argmin(ratio, axis=1)
            out[a:a + chunk] = rows[np.where(inside.any(axis=1), best_in, best_out)]
        return out

    def holds(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Whether row r's funnel slice holds each state."""
        d = self.sys.wrap(X - self.fl.x0[r])
        return np.einsum("bi,bij,bj->b", d, self.fl.form[r], d) <= self.fl.rho[r]

    def enter_rows(self, X: np.ndarray, t: float, chosen: np.ndarray, rows: np.ndarray | None = None):
        """Rows for loops entering at time t, whether each stays on its chain from now on (no
        re-look-up), and whether its chain was chosen by the ``chooser``.  ``chosen``: loops
        whose chain was chosen before (after an unexpected impact they look up plainly, as their
        test rollout did, and stay committed); ``rows``: their :meth:`lookup`, if made already."""
        r = self.lookup(X) if rows is None else rows
        held = self.holds(X, r)
        commit = (held & self.commit) | chosen
        now = chosen.copy()
        ask = ~held & ~chosen if self.chooser is not None else np.zeros(len(X), dtype=bool)
        if ask.any():
            picked, ok = self.chooser.choose(self, X[ask], t)
            r[ask] = picked
            now[ask] = ok
            commit[ask] = ok
        return r, commit, now

    def _enter(self, which: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        idx = np.nonzero(which)[0]
        r = np.empty(len(idx), dtype=int)
        for tk in np.unique(t[idx]):
            at = t[idx] == tk
            r[at], self.committed[idx[at]], self.chosen[idx[at]] = self.enter_rows(
                X[idx[at]], float(tk), self.chosen[idx[at]])
        self.piece[idx] = self.fl.piece[r]
        self.offset[idx] = self.entry_clock(X[idx], r) - t[idx]

    def entry_clock(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Clock on row r's piece at which to start tracking state X: the row's time, refined for
        hybrid systems between grid rows by Newton steps along the nominal's velocity (a walker's
        funnels are thin along the flow)."""
        fl = self.fl
        tau = fl.t[r].astype(float)
        if not self.hybrid:
            return tau
        p = fl.piece[r]
        for _ in range(2):
            i0, i1, a, x0 = self.nominal(tau, p)
            xd = (1 - a)[:, None] * fl.xd0[i0] + a[:, None] * fl.xd0[i1]
            S = fl.form[r]
            d = self.sys.wrap(X - x0)
            step = np.einsum("bi,bij,bj->b", xd, S, d) / np.maximum(np.einsum("bi,bij,bj->b", xd, S, xd), 1e-12)
            tau = np.clip(tau + np.clip(step, -self.h[p], self.h[p]), self.t0[p], self.tf[p])
        return tau

    def _reenter(self, outside: np.ndarray, t, X: np.ndarray) -> np.ndarray:
        """The loops outside their funnel (V > (1 + margin) rho) that look again and switch to
        another funnel that holds them (their piece and clock set): their indices."""
        # a loop outside every funnel looks again only every relookup_period_s (a look-up scans
        # the whole chain; doing it at every sample made walker evaluations ten times slower)
        outside = outside & (t - self.last_lookup >= self.relookup_period_s) & ~self.stay[self.piece] & ~self.committed
        if not (self.relookup and outside.any()):
            return np.zeros(0, dtype=int)
        self.last_lookup[outside] = t[outside]
        # left the current funnel (noise, a push): switch if another funnel holds the state
        r = self.lookup(X[outside])
        holds = self.holds(X[outside], r)
        idx = np.nonzero(outside)[0][holds]
        self.piece[idx] = self.fl.piece[r[holds]]
        self.offset[idx] = self.fl.t[r[holds]] - t[idx]
        return idx

    # ---- the nominal ----------------------------------------------------------------------
    def rows_at(self, tau: np.ndarray, p: np.ndarray | None = None):
        """Per closed loop, the flat rows (i0, i1) around its clock ``tau`` on its piece (or on
        pieces ``p``) and the weight a in [0, 1] between them (clamped to the piece's grid)."""
        p = self.piece if p is None else p
        g = (tau - self.t0[p]) / self.h[p]
        g0 = np.clip(np.floor(g).astype(int), 0, np.maximum(self.G[p] - 2, 0))
        a = np.clip(g - g0, 0.0, 1.0)
        a = np.where(self.G[p] > 1, a, 0.0)
        i0 = self.fl.offsets[p] + g0
        i1 = np.minimum(i0 + 1, self.fl.offsets[p + 1] - 1)
        return i0, i1, a

    def nominal(self, tau: np.ndarray, p: np.ndarray | None = None):
        """Rows, weight and nominal state at clock ``tau``; beyond a piece's ends the nominal is
        extended along its end velocity (an impact that comes late or early is then tracked
        against the pre-impact motion continued, or the post-impact motion started earlier, which
        is what the saltation matrix linearises)."""
        p = self.piece if p is None else p
        i0, i1, a = self.rows_at(tau, p)
        beyond = tau - np.clip(tau, self.t0[p], self.tf[p])
        end = np.where(beyond > 0, i1, i0)
        x0 = hermite_rows(self.fl.x0, self.fl.xd0, i0, i1, a, self.h[p]) + beyond[:, None] * self.fl.xd0[end]
        return i0, i1, a, x0

    # ---- impacts --------------------------------------------------------------------------
    def impact_time(self, x_prev: np.ndarray, u_prev: np.ndarray, t_prev, t) -> np.ndarray:
        """When the impact seen at samples t_prev -> t happened: the last pre-impact state's guard
        value over its rate (input u_prev held), clipped to the sample interval.  Restarting the
        clock at the sample instead would leave a phase error of up to one sample period, which
        the thin funnels around a gait do not forgive."""
        g = self.sys.guard(x_prev)
        rate = np.einsum("bi,bi->b", self.sys.guard_gradient(x_prev), self.sys.f(x_prev, u_prev))
        dt = np.where(rate < 0, -g / np.where(rate < 0, rate, -1.0), t - t_prev)
        return np.clip(t_prev + dt, t_prev, t)

    def _resync(self, idx: np.ndarray, t: np.ndarray) -> None:
        """Enter the post-impact piece after an expected impact."""
        p_next = self.next_piece[self.piece[idx]]
        # the clock restarts at the post-impact piece's start, so phase errors never outlive a step
        self.offset[idx] = self.t0[p_next] - self.impact_time(self.x_prev[idx], self.u_prev[idx],
                                                              self.t_prev[idx], t[idx])
        self.piece[idx] = p_next

    # ---- control ------------------------------------------------------------------------
    def __call__(self, t, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, float))
        t = np.broadcast_to(np.asarray(t, float), (len(X),)).copy()
        if self.fast.batched:
            return self.fast.call(t, np.ascontiguousarray(X))
        new = self.piece < 0
        if self.hybrid and not new.all():
            # an impact seen in the state stream: the expected one starts the next piece at its
            # start (early or late alike); an unexpected one means looking the state up again
            hit = ~new & self.sys.impact_detected(self.x_prev, X)
            if hit.any():
                expected = hit & self.impact[self.piece]
                idx = np.nonzero(expected)[0]
                if len(idx):
                    self._resync(idx, t)
                new = new | (hit & ~expected)
        hold = np.zeros(len(X))
        if self.hybrid:
            known = np.all(np.isfinite(self.x_prev), axis=1)
            hold = np.where(known, np.clip(t - self.t_prev, 0.0, None), 0.0)
            self.x_prev = X.copy()
            self.t_prev = t.copy()
        if new.any():
            self._enter(new, t, X)
        # hand over to the next piece at the end of the current one (possibly several)
        for _ in range(8):
            tau = t + self.offset
            done = ~(self.stationary | self.impact)[self.piece] & (tau > self.tf[self.piece])
            if not done.any():
                break
            p = self.piece[done]
            self.offset[done] = self.next_t[p] + (tau[done] - self.tf[p]) - t[done]
            self.piece[done] = self.next_piece[p]
        tau = t + self.offset
        fl = self.fl
        i0, i1, a, x0 = self.nominal(tau)
        a2 = a[:, None]
        d = self.sys.wrap(X - x0)
        S = fl.form[i0]
        rho = (1 - a) * fl.rho[i0] + a * fl.rho[i1]
        outside = np.einsum("bi,bij,bj->b", d, S, d) > (1.0 + self.relookup_margin) * rho
        if len(self._reenter(outside, t, X)):
            tau = t + self.offset
            i0, i1, a, x0 = self.nominal(tau)
            a2 = a[:, None]
            d = self.sys.wrap(X - x0)
        K = (1 - a2[..., None]) * fl.K[i0] + a2[..., None] * fl.K[i1]
        if self.hybrid:
            # the input is held until the next sample: feed forward the nominal input of the
            # middle of that interval (taken as long as the last one), not of its start; this
            # takes the O(dt) lag of a zero-order hold off the nominal (docs/method.md)
            j0, j1, b = self.rows_at(tau + self.feedforward_lead * hold)
            u0 = (1 - b[:, None]) * fl.u0[j0] + b[:, None] * fl.u0[j1]
        else:
            u0 = (1 - a2) * fl.u0[i0] + a2 * fl.u0[i1]
        u = self.sys.saturate(u0 - np.einsum("bij,bj->bi", K, d))
        if self.hybrid:
            self.u_prev = u
        return u

    def compiled_rollout(self, x0: np.ndarray, duration: float, dt: float, t0: float = 0.0,
                         stop_on_fall: bool = True):
        """``simulate``'s noise-free rollout of these loops in one compiled loop, or None where
        none applies (:meth:`lqrtree.closedloop.fast.CompiledPaths.rollout`)."""
        return self.fast.rollout(x0, duration, dt, t0, stop_on_fall)
