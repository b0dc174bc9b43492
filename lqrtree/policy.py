"""The tree's feedback policy: find a funnel that holds the state, track its TVLQR, hand over to
the parent at its end, and balance with the goal LQR.

:class:`BatchPolicy` runs any number of independent closed loops at once (the evaluation
rollouts); :class:`TreeController` is the single-state, stateful ``ctrl(t, x)`` of the public API,
built on the same arrays.  It only ever sees (t, x), so it works inside outside simulators.
(The tree, :class:`lqrtree.tree.Tree`, hands itself in: this module does not import it, so that
``Tree.controller`` can build a policy without an import cycle.)
"""
from __future__ import annotations

import numpy as np

from . import kernels
from .entry import EntryOptions, choose
from .systems.base import System
from .trajectory import hermite_rows


def entry_default(sys, relookup: bool = True, root_only: bool = False, entry: bool | None = None) -> bool:
    """Whether a policy's states in no funnel choose theirs by simulation (:mod:`lqrtree.entry`):
    ``entry`` if given, else the system's ``outside_fallback == "simulation"``, and then only for
    policies that re-look-up (the verifiers' own test rollouts never do) and not the goal alone."""
    if entry is not None:
        return bool(entry)
    return relookup and not root_only and sys.outside_fallback == "simulation"


class BatchPolicy:
    """Vectorised tree policy over B closed loops."""

    #: a closed loop leaves the funnel it follows only once V > (1 + margin) * rho there: short
    #: excursions past a boundary (integration, interpolation) do not make it hop between funnels
    relookup_margin: float = 1.0
    #: shortest time between two look-ups of one closed loop that is outside its funnel [s]
    relookup_period_s: float = 0.02

    def __init__(self, tree: "Tree", root_only: bool = False, relookup: bool = True,
                 relookup_margin: float | None = None, entry: bool | None = None):
        self.relookup = relookup
        if relookup_margin is not None:
            self.relookup_margin = relookup_margin
        self.tree = tree
        self.sys = tree.system
        fl = tree.flat()
        self.fl = fl
        P = len(tree.pieces)
        self.t0 = np.array([p.sol.t[0] for p in tree.pieces])
        self.tf = np.array([p.sol.t[-1] for p in tree.pieces])
        self.G = np.diff(fl.offsets)
        self.h = np.where(self.G > 1, (self.tf - self.t0) / np.maximum(self.G - 1, 1), 1.0)
        self.next_piece = np.array([p.next_piece for p in tree.pieces])
        self.next_t = np.array([tree.pieces[p.next_piece].sol.t[p.next_index] if p.next_piece >= 0 else 0.0
                                for p in tree.pieces])
        self.stationary = np.array([p.stationary for p in tree.pieces])
        # pieces that end in an impact hand over when the impact is seen, not on the clock
        self.impact = np.array([p.impact for p in tree.pieces])
        self.hybrid = bool(self.sys.hybrid)
        goal_rows = np.array([tree.pieces[i].node == 0 for i in fl.piece])
        self.allowed = (goal_rows if root_only else True) & (fl.rho > 0)
        # where no funnel holds the state: the least V/rho row of any funnel ("nearest"), or of
        # the goal's ("goal"), as the system documents (measured per system)
        self.out_allowed = self.allowed
        # which holding funnel a state follows: the least time to go (verified funnels), or the
        # least cost-to-go V (funnels that start large and are falsified: with time to go, the
        # largest ones would take every state, whatever their distance)
        self.by_cost = tree.meta.get("lookup") == "cost_to_go"
        if self.sys.outside_fallback == "goal" and (self.allowed & goal_rows).any():
            self.out_allowed = self.allowed & goal_rows
        # a loop on a limit cycle's own piece stays on it: the cycle's basin is certified by
        # rollouts that never switch (states leave the region-shaped basin for a while on their
        # way into the core), and switching from it to branches was measured to hurt (states
        # inside branch funnels of a 41-node tree: 0.83 success with switching, see README)
        self.stay = np.array([p.node == 0 and not p.stationary for p in tree.pieces])
        #: branch funnels certified by rollouts that follow the branch's chain to the goal
        #: (lqrtree.funnels.rollout): a loop that enters such a funnel stays on its chain, as
        #: the test rollouts did, instead of looking up again when it leaves the ellipsoids
        self.commit = tree.meta.get("branch_funnels") == "rollouts to the goal"
        #: states that no funnel holds choose their funnel by rollouts on the model (entry_default)
        self.entry = entry_default(self.sys, relookup, root_only, entry)
        self.entry_options = EntryOptions(**getattr(self.sys, "entry_defaults", {}))
        self._rollout_policy = None
        self.goal_piece = np.array([p.node == 0 for p in tree.pieces])
        self.piece = np.zeros(0, dtype=int)
        self.offset = np.zeros(0)
        self._P = P
        #: a phase-indexed goal (tree.transverse): loops on the goal follow its transverse law,
        #: each with its own phase, and states in its basin are sent to it
        self.tv = getattr(tree, "transverse", None)
        #: lookup_rows of one state compiled (lqrtree.kernels.lookup_kernel; None: numpy)
        self._row_kernel = kernels.lookup_kernel(self.sys, fl, self.allowed, self.out_allowed, self.by_cost)
        # trees without impacts, on a system with the base wrap and saturation: a call is one
        # compiled loop over the closed loops (kernels.fixed_point_policy; the numpy below took
        # ~60 % of a cart-pole build, in the rollouts that test the tree on its samples)
        self._fixed_point = None
        if (kernels.available() and not self.hybrid and self.tv is None
                and type(self.sys).wrap is System.wrap and type(self.sys).saturate is System.saturate):
            c = np.ascontiguousarray
            self._fixed_point = (
                c(self.t0), c(self.tf), c(self.G, dtype=np.int64), c(self.h), c(fl.offsets, dtype=np.int64),
                c(self.next_piece, dtype=np.int64), c(self.next_t), c(~(self.stationary | self.impact)),
                c(fl.x0, dtype=float), c(fl.xd0, dtype=float), c(fl.S, dtype=float), c(fl.rho, dtype=float),
                c(fl.K, dtype=float), c(fl.u0, dtype=float), c(self.sys.wrap_mask, dtype=bool),
                c(self.sys.u_min, dtype=float), c(self.sys.u_max, dtype=float))

        #: the whole noise-free rollout of such a tree, compiled (kernels.fixed_point_rollout_kernel)
        self._fixed_point_run = (kernels.fixed_point_rollout_kernel(self.sys)
                                 if self._fixed_point is not None else None)
        self.stay = np.ascontiguousarray(self.stay, dtype=bool)

        # a walker's loops that never look up on their own (the verifiers' and entry's test
        # rollouts): simulation.simulate runs them in one compiled loop (kernels.rollout)
        self._walker = None
        if self.hybrid and self.tv is None and not self.relookup and not self.entry:
            self._walker = kernels.walker_rollout_kernel(
                self.sys, fl, self._pieces(), self.impact, self.allowed, self.out_allowed, self.by_cost)

    def _pieces(self) -> dict:
        """The per-piece arrays of the compiled tracking (kernels.control_kernel)."""
        return dict(offsets=self.fl.offsets[:-1], G=self.G, next_piece=self.next_piece,
                    held=self.stationary | self.impact, stay=self.stay, t0=self.t0, tf=self.tf, h=self.h,
                    next_t=self.next_t)

    def compiled_rollout(self, x0: np.ndarray, duration: float, dt: float, t0: float = 0.0,
                         stop_on_fall: bool = True):
        """``simulation.simulate``'s rollout of these loops, noise-free, by one compiled loop: the
        Rollout's fields, the loops' piece, clock and last sample updated as the numpy calls
        would; None where it does not apply (not a walker's policy without re-look-ups and entry,
        numba off, a loop not yet placed on a piece).  Loops that fell keep the state they fell
        at, as in numpy, but their piece and clock are not followed further."""
        if self._walker is None and self._fixed_point_run is not None and len(self.piece) == len(x0):
            return self._fixed_point_rollout(x0, duration, dt, t0, stop_on_fall)
        if self._walker is None or len(self.piece) != len(x0) or (self.piece < 0).any():
            return None
        c = np.ascontiguousarray
        piece, offset = c(self.piece, dtype=np.int64).copy(), c(self.offset, dtype=float).copy()
        x_prev, t_prev, u_prev = (c(self.x_prev, dtype=float).copy(), c(self.t_prev, dtype=float).copy(),
                                  c(self.u_prev, dtype=float).copy())
        out = self._walker(x0, piece, offset, x_prev, t_prev, u_prev, t0, duration, dt,
                           self.feedforward_lead, self.impact_clock == "resync", stop_on_fall)
        self.piece, self.offset, self.x_prev, self.t_prev, self.u_prev = piece, offset, x_prev, t_prev, u_prev
        return out

    def _fixed_point_rollout(self, x0: np.ndarray, duration: float, dt: float, t0: float,
                             stop_on_fall: bool):
        """:meth:`compiled_rollout` of a tree without impacts: the compiled loop
        (kernels.fixed_point_rollout_kernel) between the steps at which a loop looks up again,
        those steps by :meth:`_call_fixed_point`'s numpy rest and simulate's step."""
        from .simulation import _rk4, freeze_falls
        B, n, m = len(x0), self.sys.n, self.sys.m
        steps = int(round(duration / dt))
        T = t0 + dt * np.arange(steps + 1)
        xs = np.empty((B, steps + 1, n))
        us = np.zeros((B, steps + 1, m))
        xs[:, 0] = x0
        fallen = np.zeros(B, dtype=bool)
        self.piece = np.ascontiguousarray(self.piece, dtype=np.int64)
        self.offset = np.ascontiguousarray(self.offset, dtype=float)
        new = self.piece < 0
        if steps and new.any():                      # the first call's entry
            self._enter(new, np.full(B, T[0]), np.ascontiguousarray(xs[:, 0]))
        self.last_lookup = np.ascontiguousarray(self.last_lookup, dtype=float)   # updated in place
        self.committed = np.ascontiguousarray(self.committed, dtype=bool)
        limit = 1.0 + self.relookup_margin
        k = 0
        while k < steps:
            k, u, outside = self._fixed_point_run(
                k, steps, dt, T, xs, us, fallen, stop_on_fall, self.piece, self.offset,
                self.relookup, self.last_lookup, self.relookup_period_s, self.stay, self.committed,
                limit, *self._fixed_point)
            if k >= steps:
                break
            t, X = np.full(B, T[k]), np.ascontiguousarray(xs[:, k])
            us[:, k] = u = self._look_up_again(u, outside, t, X)
            xs[:, k + 1] = freeze_falls(self.sys, _rk4(self.sys, X, u, dt), xs[:, k], fallen, stop_on_fall)
            k += 1
        us[:, -1] = us[:, -2] if steps else 0.0
        return T, xs, us, np.zeros(B, dtype=int), fallen, [[] for _ in range(B)]

    # ---- state --------------------------------------------------------------------------
    def reset(self, batch: int = 1) -> None:
        self.piece = np.full(batch, -1)
        self.offset = np.zeros(batch)
        self.x_prev = np.full((batch, self.sys.n), np.nan)
        self.t_prev = np.zeros(batch)
        self.u_prev = np.zeros((batch, self.sys.m))
        self.last_lookup = np.full(batch, -np.inf)
        self.goal_tau = np.full(batch, np.nan)
        self.committed = np.zeros(batch, dtype=bool)
        self.chosen = np.zeros(batch, dtype=bool)

    def select(self, keep: np.ndarray) -> None:
        """Keep only the closed loops ``keep`` (a mask or indices), in that order."""
        for name in ("piece", "offset", "x_prev", "t_prev", "u_prev", "last_lookup", "goal_tau", "committed",
                     "chosen"):
            setattr(self, name, getattr(self, name)[keep])

    def lookup(self, X: np.ndarray) -> np.ndarray:
        """Best flat row per state: inside a funnel with the least time to go (ties: deepest
        inside) or, for trees that say ``meta["lookup"] == "cost_to_go"``, the least V; states
        in no funnel get the row with the smallest V / rho.  A phase-indexed goal's basin comes
        first: states in it go to the goal."""
        if self.tv is not None:
            inb = self.tv.contains(self.sys, X)
            if inb.any():
                out = np.zeros(len(X), dtype=int)          # the goal's first row: its law reads no clock
                if (~inb).any():
                    out[~inb] = self.lookup_rows(X[~inb])
                return out
        return self.lookup_rows(X)

    def lookup_rows(self, X: np.ndarray) -> np.ndarray:
        """:meth:`lookup` among the flat rows' funnel slices only."""
        fl = self.fl
        if len(X) == 1 and self._row_kernel is not None:
            return np.array([self._row_kernel(X[0])])        # the same choice, compiled
        if len(X) == 1:
            # one state (the single-loop controller): the tree's box-prefiltered containment test
            # touches only the rows whose bounding boxes hold it
            cand = self.tree.containing(X[0])
            cand = cand[self.allowed[cand]]
            if len(cand):
                v = self.tree.values(X[0], cand)
                key = v if self.by_cost else fl.tgo[cand] + 1e-3 * v / fl.rho[cand]
                return np.array([cand[np.argmin(key)]])
        rows = np.nonzero(self.allowed)[0]
        out = np.empty(len(X), dtype=int)
        chunk = max(1, 2_000_000 // max(len(rows), 1))
        for a in range(0, len(X), chunk):
            Xc = X[a:a + chunk]
            d = self.sys.wrap(Xc[:, None, :] - fl.x0[rows][None])
            v = np.einsum("bki,kij,bkj->bk", d, fl.S[rows], d)
            ratio = v / fl.rho[rows]
            inside = ratio <= 1.0
            key = v if self.by_cost else fl.tgo[rows][None] + 1e-3 * ratio
            score = np.where(inside, key, np.inf)
            best_in = np.argmin(score, axis=1)
            best_out = np.argmin(np.where(self.out_allowed[rows][None], ratio, np.inf), axis=1)
            out[a:a + chunk] = rows[np.where(inside.any(axis=1), best_in, best_out)]
        return out

    #: "resync": an impact restarts the clock at the post-impact piece's start, so phase errors
    #: never outlive a step; "continue": the clock runs on through the impact (the timing the
    #: saltation matrix linearises, nominals extended beyond their ends).  Measured on the gait,
    #: 20 steps at sigma = 0.05, 40 rollouts: resync 0 falls (200 Hz and 1 kHz), continue 1 and 4
    impact_clock: str = "resync"
    #: hybrid systems: feed forward the nominal input this fraction of a sample interval ahead
    feedforward_lead: float = 0.5

    def _impact_time(self, idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        """When the impact seen at samples t_prev -> t happened: the last pre-impact state's guard
        value over its rate (input held), clipped to the sample interval.  Restarting the clock at
        the sample instead would leave a phase error of up to one sample period, which the thin
        funnels around a gait do not forgive."""
        xp = self.x_prev[idx]
        g = self.sys.guard(xp)
        rate = np.einsum("bi,bi->b", self.sys.guard_gradient(xp), self.sys.f(xp, self.u_prev[idx]))
        tp = self.t_prev[idx]
        dt = np.where(rate < 0, -g / np.where(rate < 0, rate, -1.0), t[idx] - tp)
        return np.clip(tp + dt, tp, t[idx])

    def _resync(self, idx: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        """Enter the post-impact piece after an expected impact."""
        p = self.piece[idx]
        p_next = self.next_piece[p]
        t_imp = self._impact_time(idx, t)
        if self.impact_clock == "continue":
            late = (t_imp + self.offset[idx]) - self.tf[p]
            self.offset[idx] = self.t0[p_next] + late - t_imp
        else:
            self.offset[idx] = self.t0[p_next] - t_imp
        self.piece[idx] = p_next

    def resync_one(self, piece: int, offset: float, t_prev: float, x_prev: np.ndarray,
                   u_prev: np.ndarray, t: float, x: np.ndarray) -> tuple[int, float]:
        """One closed loop's handover at the expected impact seen between its sample (t_prev,
        x_prev, input u_prev) and (t, x): its (piece, clock offset) after it, as :meth:`__call__`
        enters the post-impact piece (the policy's loops become this one)."""
        self.piece, self.offset, self.t_prev = np.array([piece]), np.array([offset]), np.array([t_prev])
        self.x_prev, self.u_prev = x_prev[None], u_prev[None]
        self._resync(np.array([0]), np.array([t]), x[None])
        return int(self.piece[0]), float(self.offset[0])

    def start_at(self, rows: np.ndarray, t: float = 0.0) -> None:
        """Start each closed loop on the given flat rows (instead of looking the state up)."""
        self.piece = self.fl.piece[rows].copy()
        self.offset = self.fl.t[rows] - t

    def _enter(self, which: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        idx = np.nonzero(which)[0]
        r = np.empty(len(idx), dtype=int)
        for tk in np.unique(t[idx]):
            at = t[idx] == tk
            r[at], self.committed[idx[at]], self.chosen[idx[at]] = self.enter_rows(
                X[idx[at]], float(tk), self.chosen[idx[at]])
        self.piece[idx] = self.fl.piece[r]
        self.offset[idx] = self.entry_clock(X[idx], r) - t[idx]

    def enter_rows(self, X: np.ndarray, t: float, chosen: np.ndarray, rows: np.ndarray | None = None):
        """Rows for loops entering at time t, whether each stays on its chain from now on
        (no re-look-up), and whether it entered by simulation.  ``chosen``: loops that entered
        by simulation before (after an unexpected impact they look up plainly, as their test
        rollout did, and stay committed); ``rows``: their :meth:`lookup`, if made already."""
        r = self.lookup(X) if rows is None else rows
        held = self.holds(X, r)
        commit = (held & self.commit) | chosen
        now = chosen.copy()
        ask = ~held & ~chosen if self.entry else np.zeros(len(X), dtype=bool)
        if ask.any():
            picked, ok = choose(self, X[ask], t, self.entry_options)
            r[ask] = picked
            now[ask] = ok
            commit[ask] = ok
        return r, commit, now

    def rollout_policy(self) -> "BatchPolicy":
        """The policy that entry's test rollouts run under, made once: the same tree, no entry,
        no re-look-up (its loops are set by ``reset`` and their piece and clock)."""
        if self._rollout_policy is None:
            self._rollout_policy = BatchPolicy(self.tree, relookup=False, entry=False)
        return self._rollout_policy

    def holds(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Whether row r's funnel slice holds each state."""
        d = self.sys.wrap(X - self.fl.x0[r])
        return np.einsum("bi,bij,bj->b", d, self.fl.S[r], d) <= self.fl.rho[r]

    def entry_clock(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Clock on row r's piece at which to start tracking state X: the row's time, refined for
        hybrid systems between grid rows by Newton steps along the nominal's velocity (a walker's
        funnels are thin along the flow)."""
        fl = self.fl
        tau = fl.t[r].astype(float)
        if not self.hybrid:
            return tau
        keep = self.piece
        self.piece = fl.piece[r]
        try:
            p = self.piece
            for _ in range(2):
                i0, i1, a, x0 = self.nominal(tau)
                xd = (1 - a)[:, None] * fl.xd0[i0] + a[:, None] * fl.xd0[i1]
                S = fl.S[r]
                d = self.sys.wrap(X - x0)
                step = np.einsum("bi,bij,bj->b", xd, S, d) / np.maximum(np.einsum("bi,bij,bj->b", xd, S, xd), 1e-12)
                tau = np.clip(tau + np.clip(step, -self.h[p], self.h[p]), self.t0[p], self.tf[p])
        finally:
            self.piece = keep
        return tau

    def rows_at(self, tau: np.ndarray):
        """Per closed loop, the flat rows (i0, i1) around its clock ``tau`` on its piece and the
        weight a in [0, 1] between them (clamped to the piece's grid)."""
        p = self.piece
        g = (tau - self.t0[p]) / self.h[p]
        g0 = np.clip(np.floor(g).astype(int), 0, np.maximum(self.G[p] - 2, 0))
        a = np.clip(g - g0, 0.0, 1.0)
        a = np.where(self.G[p] > 1, a, 0.0)
        i0 = self.fl.offsets[p] + g0
        i1 = np.minimum(i0 + 1, self.fl.offsets[p + 1] - 1)
        return i0, i1, a

    def nominal(self, tau: np.ndarray):
        """Rows, weight and nominal state at clock ``tau``; beyond a piece's ends the nominal is
        extended along its end velocity (an impact that comes late or early is then tracked
        against the pre-impact motion continued, or the post-impact motion started earlier, which
        is what the saltation matrix linearises)."""
        i0, i1, a = self.rows_at(tau)
        p = self.piece
        beyond = tau - np.clip(tau, self.t0[p], self.tf[p])
        end = np.where(beyond > 0, i1, i0)
        x0 = hermite_rows(self.fl.x0, self.fl.xd0, i0, i1, a, self.h[p]) + beyond[:, None] * self.fl.xd0[end]
        return i0, i1, a, x0

    # ---- control ------------------------------------------------------------------------
    def _compiled_call(self, t, X: np.ndarray, piece, offset, hand_over: bool = True,
                       limit: float = np.inf):
        """kernels.fixed_point_policy on these loops (all of them, or the ones re-entered)."""
        outside = np.empty(len(X), dtype=bool)
        u = kernels.fixed_point_policy(t, X, piece, offset, hand_over, *self._fixed_point, limit, outside)
        return u, outside

    def _call_fixed_point(self, t, X: np.ndarray) -> np.ndarray:
        """:meth:`__call__` of a tree without impacts, by the compiled loop."""
        new = self.piece < 0
        if new.any():
            self._enter(new, t, X)
        u, outside = self._compiled_call(t, X, self.piece, self.offset, limit=1.0 + self.relookup_margin)
        return self._look_up_again(u, outside, t, X)

    def _look_up_again(self, u: np.ndarray, outside: np.ndarray, t, X: np.ndarray) -> np.ndarray:
        """The inputs ``u`` of a compiled call with the loops that left their funnel looked up
        again (:meth:`_reenter`) and their inputs made on the funnel found."""
        idx = self._reenter(outside, t, X)
        if len(idx):
            u[idx] = self._compiled_call(t[idx], np.ascontiguousarray(X[idx]), self.piece[idx],
                                         self.offset[idx], hand_over=False)[0]
        return u

    def _reenter(self, outside: np.ndarray, t, X: np.ndarray) -> np.ndarray:
        """The loops outside their funnel (V > (1 + margin) rho) that look again and switch to
        another funnel that holds them (their piece and clock set): their indices."""
        # a loop outside every funnel looks again only every relookup_period_s (a look-up scans
        # the whole tree; doing it at every sample made walker evaluations ten times slower)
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

    def __call__(self, t, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, float))
        t = np.broadcast_to(np.asarray(t, float), (len(X),)).copy()
        if self._fixed_point is not None:
            return self._call_fixed_point(t, np.ascontiguousarray(X))
        new = self.piece < 0
        if self.hybrid and not new.all():
            # an impact seen in the state stream: the expected one starts the next piece at its
            # start (early or late alike); an unexpected one means looking the state up again
            hit = ~new & self.sys.impact_detected(self.x_prev, X)
            if hit.any():
                expected = hit & self.impact[self.piece]
                idx = np.nonzero(expected)[0]
                if len(idx):
                    self._resync(idx, t, X)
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
        S = fl.S[i0]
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
            # takes the O(dt) lag of a zero-order hold off the nominal (measured on the gait at
            # 1 kHz: V after one step of the nominal 4e-3 without, far below with)
            j0, j1, b = self.rows_at(tau + self.feedforward_lead * hold)
            u0 = (1 - b[:, None]) * fl.u0[j0] + b[:, None] * fl.u0[j1]
        else:
            u0 = (1 - a2) * fl.u0[i0] + a2 * fl.u0[i1]
        u = self.sys.saturate(u0 - np.einsum("bij,bj->bi", K, d))
        if self.tv is not None:
            u = self._goal_law(X, u, hit if self.hybrid and not new.all() else None)
        if self.hybrid:
            self.u_prev = u
        return u

    def _goal_law(self, X: np.ndarray, u: np.ndarray, struck) -> np.ndarray:
        """Loops on the goal take the transverse law at their own phase (from the last one, from the
        first section after a strike, by the global search when unknown)."""
        on = self.stay[self.piece]
        self.goal_tau[~on] = np.nan
        if not on.any():
            return u
        fr = self.tv.core.frame
        guess = self.goal_tau[on]
        if struck is not None:
            guess = np.where(struck[on], fr.t[0], guess)
        guess = np.where(np.isfinite(guess), guess, -1e3)       # far off: the search takes over
        tau, _ = fr.phase(X[on], guess)
        self.goal_tau[on] = tau
        from .control.transverse import transverse_law
        u = u.copy()
        u[on] = transverse_law(self.tv.core.lqr, self.sys, X[on], tau)
        return u


class TreeController:
    """``ctrl(t, x) -> u`` for one closed loop (SPEC §4); ``reset()`` forgets the funnel in use.

    Same decisions as :class:`BatchPolicy` (whose look-up it uses on entry and after leaving a
    funnel), but the per-call path works on one piece's rows with scalar arithmetic, because numpy's
    per-call overhead dominates for a single state: compiled (lqrtree.kernels.control_kernel) where
    numba runs, else in numpy (:meth:`_track`), the same arithmetic in the same order.  Impacts,
    entries, look-ups and a transverse goal's law stay in Python around it.
    """

    def __init__(self, tree: "Tree", root_only: bool = False, entry: bool | None = None):
        self._b = b = BatchPolicy(tree, root_only=root_only, entry=entry)
        self._wrap = np.nonzero(tree.system.wrap_mask)[0]
        self._umin, self._umax = tree.system.u_min, tree.system.u_max
        self._shape, self._m = (tree.system.n,), tree.system.m
        #: the compiled call (lqrtree.kernels.control_kernel; None: numpy), made and run once here
        #: with the compiled look-up, so that no call of the loop pays their loading (or compiling)
        self._step = kernels.control_kernel(b.sys, b.fl, b._pieces())
        if self._step is not None:
            self._step(0.0, b.fl.x0[0].copy(), 0, 0.0, True, 1.0, False, 0.0, np.empty(len(self._umin)))
            b.lookup_rows(b.fl.x0[:1].copy())
        self.reset()

    def reset(self) -> None:
        self._p = -1
        self._offset = 0.0
        self._x_prev = None
        self._t_prev = 0.0
        self._u_prev = np.zeros(len(self._umin))
        self._last_lookup = -np.inf
        self._goal_tau, self._x_prev_goal = None, None
        self._committed = False
        self._chosen = False
        self._looked = None

    def _lookup(self, x: np.ndarray) -> np.ndarray:
        """BatchPolicy.lookup of x; the last answer again for the same state (a loop that enters
        outside every funnel is looked up a second time by the same call, see :meth:`_relook`)."""
        if self._looked is None or not np.array_equal(self._looked[0], x):
            self._looked = (x.copy(), self._b.lookup(x[None]))
        return self._looked[1]

    def _enter(self, t: float, x: np.ndarray) -> None:
        b = self._b
        r, commit, chosen = b.enter_rows(x[None], t, np.array([self._chosen]), self._lookup(x).copy())
        self._p = int(b.fl.piece[r[0]])
        self._offset = float(b.entry_clock(x[None], r)[0]) - t
        self._committed, self._chosen = bool(commit[0]), bool(chosen[0])

    def _grid(self, p: int, tau: float) -> tuple[int, int, float]:
        """Flat rows around clock ``tau`` on piece p and the weight between them (clamped to the
        piece, as BatchPolicy.rows_at)."""
        b = self._b
        G = b.G[p]
        if G > 1:
            g = (tau - b.t0[p]) / b.h[p]
            g0 = min(max(int(g), 0), G - 2)
            a = min(max(g - g0, 0.0), 1.0)
        else:
            g0, a = 0, 0.0
        i0 = int(b.fl.offsets[p]) + g0
        return i0, (i0 + 1 if G > 1 else i0), a

    def _rows(self, t: float, x: np.ndarray):
        b, fl = self._b, self._b.fl
        p = self._p
        tau = t + self._offset
        if not (b.stationary[p] or b.impact[p]):
            for _ in range(8):
                if tau <= b.tf[p]:
                    break
                self._offset = b.next_t[p] + (tau - b.tf[p]) - t
                p = self._p = int(b.next_piece[p])
                tau = t + self._offset
                if b.stationary[p] or b.impact[p]:
                    break
        G = b.G[p]
        i0, i1, a = self._grid(p, tau)
        if G > 1:
            a2, a3 = a * a, a * a * a
            hp = b.h[p]
            x0 = ((2 * a3 - 3 * a2 + 1) * fl.x0[i0] + (a3 - 2 * a2 + a) * hp * fl.xd0[i0]
                  + (-2 * a3 + 3 * a2) * fl.x0[i1] + (a3 - a2) * hp * fl.xd0[i1])
        else:
            x0 = fl.x0[i0]
        if tau > b.tf[p]:                       # nominal extended as in BatchPolicy.nominal
            x0 = x0 + (tau - b.tf[p]) * fl.xd0[i1]
        elif tau < b.t0[p]:
            x0 = x0 + (tau - b.t0[p]) * fl.xd0[i0]
        d = x - x0
        for k in self._wrap:
            d[k] = (d[k] + np.pi) % (2 * np.pi) - np.pi
        return i0, i1, a, d

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=float)
        t = float(t)
        b = self._b
        hold = 0.0
        if b.hybrid:
            if self._x_prev is not None:
                hold = max(t - self._t_prev, 0.0)
            if self._p >= 0 and b.sys.impact_detected(self._x_prev, x):
                if b.impact[self._p]:
                    # the batch policy's re-synchronisation, on a one-element batch
                    self._p, self._offset = b.resync_one(self._p, self._offset, self._t_prev, self._x_prev,
                                                         self._u_prev, t, x)
                else:
                    self._p = -1
            self._x_prev = x.copy()
            self._t_prev = t
        if self._p < 0:
            self._enter(t, x)
        u = self._track(t, x, hold) if self._step is None else self._track_compiled(t, x, hold)
        if b.tv is not None:
            u = self._goal_law(x, u)
        self._u_prev = u
        return u

    def _relook(self, t: float, x: np.ndarray) -> bool:
        """Pushed out of the funnel being tracked: take another one if it holds the state (True)."""
        fl = self._b.fl
        self._last_lookup = t
        r = int(self._lookup(x)[0])
        dn = self._b.sys.wrap(x - fl.x0[r])
        if dn @ fl.S[r] @ dn <= fl.rho[r]:
            self._p = int(fl.piece[r])
            self._offset = float(fl.t[r]) - t
            return True
        return False

    def _track(self, t: float, x: np.ndarray, hold: float) -> np.ndarray:
        """The input from the piece being tracked (numpy): hand-overs, re-look-up, TVLQR."""
        b, fl = self._b, self._b.fl
        i0, i1, a, d = self._rows(t, x)
        rho = fl.rho[i0] + a * (fl.rho[i1] - fl.rho[i0])
        if (b.relookup and not b.stay[self._p] and not self._committed
                and d @ fl.S[i0] @ d > (1.0 + b.relookup_margin) * rho
                and t - self._last_lookup >= b.relookup_period_s):
            if self._relook(t, x):
                i0, i1, a, d = self._rows(t, x)
        K = fl.K[i0] + a * (fl.K[i1] - fl.K[i0])
        if b.hybrid and hold > 0:
            # BatchPolicy's mid-interval feed-forward
            j0, j1, w = self._grid(self._p, t + self._offset + b.feedforward_lead * hold)
            u0 = fl.u0[j0] + w * (fl.u0[j1] - fl.u0[j0])
        else:
            u0 = fl.u0[i0] + a * (fl.u0[i1] - fl.u0[i0])
        return np.minimum(np.maximum(u0 - K @ d, self._umin), self._umax)

    def _track_compiled(self, t: float, x: np.ndarray, hold: float) -> np.ndarray:
        """:meth:`_track` in one compiled call (two when the loop takes another funnel)."""
        b = self._b
        if x.shape != self._shape:
            raise ValueError(f"expected a state of shape {self._shape}, got {x.shape}")
        u = np.empty(self._m)
        ff = hold > 0.0                          # hybrid systems only (hold is 0 otherwise)
        lead = b.feedforward_lead * hold
        check = b.relookup and not self._committed and t - self._last_lookup >= b.relookup_period_s
        margin = float(b.relookup_margin)
        self._p, self._offset, look = self._step(t, x, self._p, self._offset, check, margin, ff, lead, u)
        if look and self._relook(t, x):
            self._p, self._offset, _ = self._step(t, x, self._p, self._offset, False, margin, ff, lead, u)
        return u

    def _goal_law(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """BatchPolicy._goal_law for this loop (its phase kept from call to call)."""
        b = self._b
        if not b.stay[self._p]:
            self._goal_tau = None
            return u
        fr = b.tv.core.frame
        guess = None if self._goal_tau is None else np.array([self._goal_tau])
        if guess is not None and self._x_prev_goal is not None and b.sys.impact_detected(self._x_prev_goal, x):
            guess = np.array([fr.t[0]])
        tau, _ = fr.phase(x[None], guess)
        self._goal_tau, self._x_prev_goal = float(tau[0]), x.copy()
        from .control.transverse import transverse_law
        return transverse_law(b.tv.core.lqr, b.sys, x[None], tau)[0]

    @property
    def piece(self) -> int:
        """Index of the piece being tracked (-1 before the first call)."""
        return self._p
