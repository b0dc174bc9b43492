"""The tree's feedback policy: find a funnel that holds the state, track its TVLQR, hand over to
the parent at its end, and balance with the goal LQR.

:class:`BatchPolicy` runs any number of independent closed loops at once (the evaluation
rollouts); :class:`TreeController` is the single-state, stateful ``ctrl(t, x)`` of the public API,
built on the same arrays.  It only ever sees (t, x), so it works inside outside simulators.
"""
from __future__ import annotations

import numpy as np

from .tree import Tree


class BatchPolicy:
    """Vectorised tree policy over B closed loops."""

    #: a closed loop leaves the funnel it follows only once V > (1 + margin) * rho there: short
    #: excursions past a boundary (integration, interpolation) do not make it hop between funnels
    relookup_margin: float = 1.0

    def __init__(self, tree: Tree, root_only: bool = False, relookup: bool = True,
                 relookup_margin: float | None = None):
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
        self.G = np.diff(fl["offsets"])
        self.h = np.where(self.G > 1, (self.tf - self.t0) / np.maximum(self.G - 1, 1), 1.0)
        self.next_piece = np.array([p.next_piece for p in tree.pieces])
        self.next_t = np.array([tree.pieces[p.next_piece].sol.t[p.next_index] if p.next_piece >= 0 else 0.0
                                for p in tree.pieces])
        self.stationary = np.array([p.stationary for p in tree.pieces])
        # pieces that end in an impact hand over when the impact is seen, not on the clock
        self.impact = np.array([p.impact for p in tree.pieces])
        self.hybrid = bool(self.sys.hybrid)
        allowed = np.ones(len(fl["rho"]), dtype=bool)
        if root_only:
            allowed = np.array([tree.pieces[i].node == 0 for i in fl["piece"]])
        self.allowed = allowed & (fl["rho"] > 0)
        self.piece = np.zeros(0, dtype=int)
        self.offset = np.zeros(0)
        self._P = P

    # ---- state --------------------------------------------------------------------------
    def reset(self, batch: int = 1) -> None:
        self.piece = np.full(batch, -1)
        self.offset = np.zeros(batch)
        self.x_prev = np.full((batch, self.sys.n), np.nan)
        self.t_prev = np.zeros(batch)

    def lookup(self, X: np.ndarray) -> np.ndarray:
        """Best flat row per state: inside a funnel with the least time to go (ties: deepest
        inside); states in no funnel get the row with the smallest V / rho."""
        fl = self.fl
        if len(X) == 1:
            # one state (the single-loop controller): the tree's box-prefiltered containment test
            # touches only the rows whose bounding boxes hold it
            cand = self.tree.containing(X[0])
            cand = cand[self.allowed[cand]]
            if len(cand):
                ratio = self.tree.values(X[0], cand) / fl["rho"][cand]
                return np.array([cand[np.argmin(fl["tgo"][cand] + 1e-3 * ratio)]])
        rows = np.nonzero(self.allowed)[0]
        out = np.empty(len(X), dtype=int)
        chunk = max(1, 2_000_000 // max(len(rows), 1))
        for a in range(0, len(X), chunk):
            Xc = X[a:a + chunk]
            d = self.sys.wrap(Xc[:, None, :] - fl["x0"][rows][None])
            v = np.einsum("bki,kij,bkj->bk", d, fl["S"][rows], d)
            ratio = v / fl["rho"][rows]
            inside = ratio <= 1.0
            score = np.where(inside, fl["tgo"][rows][None] + 1e-3 * ratio, np.inf)
            best_in = np.argmin(score, axis=1)
            best_out = np.argmin(ratio, axis=1)
            out[a:a + chunk] = rows[np.where(inside.any(axis=1), best_in, best_out)]
        return out

    #: "resync": an impact restarts the clock at the post-impact piece's start, so phase errors
    #: never outlive a step; "continue": the clock runs on through the impact (the timing the
    #: saltation matrix linearises, nominals extended beyond their ends).  Measured on the gait,
    #: 20 steps at sigma = 0.05, 40 rollouts: resync 0 falls (200 Hz and 1 kHz), continue 1 and 4
    impact_clock: str = "resync"

    def _resync(self, idx: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        """Enter the post-impact piece after an expected impact."""
        p = self.piece[idx]
        p_next = self.next_piece[p]
        if self.impact_clock == "continue":
            late = (t[idx] + self.offset[idx]) - self.tf[p]
            self.offset[idx] = self.t0[p_next] + late - t[idx]
        else:
            self.offset[idx] = self.t0[p_next] - t[idx]
        self.piece[idx] = p_next

    def start_at(self, rows: np.ndarray, t: float = 0.0) -> None:
        """Start each closed loop on the given flat rows (instead of looking the state up)."""
        self.piece = self.fl["piece"][rows].copy()
        self.offset = self.fl["t"][rows] - t

    def _enter(self, which: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        r = self.lookup(X[which])
        self.piece[which] = self.fl["piece"][r]
        self.offset[which] = self.fl["t"][r] - t[which]

    def _interp(self, tau: np.ndarray):
        p = self.piece
        g = (tau - self.t0[p]) / self.h[p]
        g0 = np.clip(np.floor(g).astype(int), 0, np.maximum(self.G[p] - 2, 0))
        a = np.clip(g - g0, 0.0, 1.0)
        a = np.where(self.G[p] > 1, a, 0.0)
        i0 = self.fl["offsets"][p] + g0
        i1 = np.minimum(i0 + 1, self.fl["offsets"][p + 1] - 1)
        return i0, i1, a

    def _nominal(self, tau: np.ndarray):
        """Rows, weight and nominal state at clock ``tau``; beyond a piece's ends the nominal is
        extended along its end velocity (an impact that comes late or early is then tracked
        against the pre-impact motion continued, or the post-impact motion started earlier, which
        is what the saltation matrix linearises)."""
        i0, i1, a = self._interp(tau)
        p = self.piece
        beyond = tau - np.clip(tau, self.t0[p], self.tf[p])
        end = np.where(beyond > 0, i1, i0)
        x0 = (1 - a[:, None]) * self.fl["x0"][i0] + a[:, None] * self.fl["x0"][i1] \
            + beyond[:, None] * self.fl["xd0"][end]
        return i0, i1, a, x0

    # ---- control ------------------------------------------------------------------------
    def __call__(self, t, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, float))
        t = np.broadcast_to(np.asarray(t, float), (len(X),)).copy()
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
        if self.hybrid:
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
        i0, i1, a, x0 = self._nominal(tau)
        a2 = a[:, None]
        d = self.sys.wrap(X - x0)
        S = fl["S"][i0]
        rho = (1 - a) * fl["rho"][i0] + a * fl["rho"][i1]
        outside = np.einsum("bi,bij,bj->b", d, S, d) > (1.0 + self.relookup_margin) * rho
        if self.relookup and outside.any():
            # left the current funnel (noise, a push): switch if another funnel holds the state
            r = self.lookup(X[outside])
            d_new = self.sys.wrap(X[outside] - fl["x0"][r])
            holds = np.einsum("bi,bij,bj->b", d_new, fl["S"][r], d_new) <= fl["rho"][r]
            idx = np.nonzero(outside)[0][holds]
            if len(idx):
                self.piece[idx] = fl["piece"][r[holds]]
                self.offset[idx] = fl["t"][r[holds]] - t[idx]
                tau = t + self.offset
                i0, i1, a, x0 = self._nominal(tau)
                a2 = a[:, None]
                d = self.sys.wrap(X - x0)
        u0 = (1 - a2) * fl["u0"][i0] + a2 * fl["u0"][i1]
        K = (1 - a2[..., None]) * fl["K"][i0] + a2[..., None] * fl["K"][i1]
        return self.sys.saturate(u0 - np.einsum("bij,bj->bi", K, d))


class TreeController:
    """``ctrl(t, x) -> u`` for one closed loop (SPEC §4); ``reset()`` forgets the funnel in use.

    Same decisions as :class:`BatchPolicy` (whose look-up it uses on entry and after leaving a
    funnel), but the per-call path works on one piece's rows with scalar arithmetic, because numpy's
    per-call overhead dominates for a single state.
    """

    def __init__(self, tree: Tree, root_only: bool = False):
        self._b = BatchPolicy(tree, root_only=root_only)
        self._wrap = np.nonzero(tree.system.wrap_mask)[0]
        self._umin, self._umax = tree.system.u_min, tree.system.u_max
        self.reset()

    def reset(self) -> None:
        self._p = -1
        self._offset = 0.0
        self._x_prev = None
        self._t_prev = 0.0

    def _enter(self, t: float, x: np.ndarray) -> None:
        b = self._b
        r = int(b.lookup(x[None])[0])
        self._p = int(b.fl["piece"][r])
        self._offset = float(b.fl["t"][r]) - t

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
        if G > 1:
            g = (tau - b.t0[p]) / b.h[p]
            g0 = min(max(int(g), 0), G - 2)
            a = min(max(g - g0, 0.0), 1.0)
        else:
            g0, a = 0, 0.0
        i0 = int(fl["offsets"][p]) + g0
        i1 = i0 + 1 if G > 1 else i0
        x0 = fl["x0"][i0] + a * (fl["x0"][i1] - fl["x0"][i0])
        if tau > b.tf[p]:                       # nominal extended as in BatchPolicy._nominal
            x0 = x0 + (tau - b.tf[p]) * fl["xd0"][i1]
        elif tau < b.t0[p]:
            x0 = x0 + (tau - b.t0[p]) * fl["xd0"][i0]
        d = x - x0
        for k in self._wrap:
            d[k] = (d[k] + np.pi) % (2 * np.pi) - np.pi
        return i0, i1, a, d

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        t = float(t)
        b = self._b
        if b.hybrid:
            if self._p >= 0 and b.sys.impact_detected(self._x_prev, x):
                if b.impact[self._p]:
                    # the batch policy's re-synchronisation, on a one-element batch
                    b.piece, b.offset, b.t_prev = np.array([self._p]), np.array([self._offset]), np.array([self._t_prev])
                    b._resync(np.array([0]), np.array([t]), x[None])
                    self._p, self._offset = int(b.piece[0]), float(b.offset[0])
                else:
                    self._p = -1
            self._x_prev = x.copy()
            self._t_prev = t
        if self._p < 0:
            self._enter(t, x)
        fl = self._b.fl
        i0, i1, a, d = self._rows(t, x)
        rho = fl["rho"][i0] + a * (fl["rho"][i1] - fl["rho"][i0])
        if self._b.relookup and d @ fl["S"][i0] @ d > (1.0 + self._b.relookup_margin) * rho:
            # pushed out of the funnel being tracked: take another one if it holds the state
            r = int(self._b.lookup(x[None])[0])
            dn = self._b.sys.wrap(x - fl["x0"][r])
            if dn @ fl["S"][r] @ dn <= fl["rho"][r]:
                self._p = int(fl["piece"][r])
                self._offset = float(fl["t"][r]) - t
                i0, i1, a, d = self._rows(t, x)
        u0 = fl["u0"][i0] + a * (fl["u0"][i1] - fl["u0"][i0])
        K = fl["K"][i0] + a * (fl["K"][i1] - fl["K"][i0])
        return np.minimum(np.maximum(u0 - K @ d, self._umin), self._umax)

    @property
    def piece(self) -> int:
        """Index of the piece being tracked (-1 before the first call)."""
        return self._p
