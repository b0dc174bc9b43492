"""The tree's policy for one closed loop, ``ctrl(t, x) -> u`` (SPEC §4): stateful, it only ever
sees (t, x), so it works inside outside simulators (it detects impacts from the state stream)."""
from __future__ import annotations

import numpy as np

from .batch import BatchPolicy


class TreeController:
    """``ctrl(t, x) -> u`` for one closed loop (SPEC §4); ``reset()`` forgets the funnel in use.

    The :class:`BatchPolicy`'s decisions on one loop.  Where numba runs, the tracking law is one
    call of its compiled implementation (lqrtree.kernels.control_one, the law of the batch
    policy's compiled paths: numpy's per-call overhead dominates for a single state), hand-overs
    and the clock's restart at an expected impact included; the impact's instant, entries and
    re-look-ups are the batch policy's (impact_time, enter_rows, entry_clock, lookup, holds).
    Elsewhere it is the batch policy on a batch of one.
    """

    def __init__(self, tree, root_only: bool = False, entry: bool | None = None):
        self._b = b = BatchPolicy(tree, root_only=root_only, entry=entry)
        self._shape, self._m = (tree.system.n,), tree.system.m
        #: the compiled call (kernels.control_one by CompiledPaths.step; None: the batch policy),
        #: run once here with the compiled look-up, so that no call of the loop pays their loading
        self._step = b.fast.step if b.fast.arrays is not None else None
        if self._step is not None:
            self._step(0.0, b.fl.x0[0].copy(), 0, 0.0, np.nan, 2.0, 0.0, np.empty(self._m))
            b.lookup(b.fl.x0[:1].copy())
        self.reset()

    def reset(self) -> None:
        self._b.reset(1)
        self._p = -1
        self._offset = 0.0
        self._x_prev = None
        self._t_prev = 0.0
        self._u_prev = np.zeros(self._m)
        self._last_lookup = -np.inf
        self._committed = False
        self._chosen = False
        self._recheck = np.inf
        self._looked = None

    def _lookup(self, x: np.ndarray) -> np.ndarray:
        """BatchPolicy.lookup of x; the last answer again for the same state (a loop that enters
        outside every funnel is looked up a second time by the same call: :meth:`_relook`)."""
        if self._looked is None or not np.array_equal(self._looked[0], x):
            self._looked = (x.copy(), self._b.lookup(x[None]))
        return self._looked[1]

    def _enter(self, t: float, x: np.ndarray) -> None:
        b = self._b
        rows = self._lookup(x)
        r, commit, chosen = b.enter_rows(x[None], t, np.array([self._chosen]), rows.copy())
        self._p = int(b.fl.piece[r[0]])
        self._offset = float(b.entry_clock(x[None], r)[0]) - t
        self._recheck = t + b.chooser.recheck_s if chosen[0] and not self._chosen else self._recheck
        self._committed, self._chosen = bool(commit[0]), bool(chosen[0])

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=float)
        if x.shape != self._shape:
            raise ValueError(f"expected a state of shape {self._shape}, got {x.shape}")
        t = float(t)
        if self._step is None:
            return self._b(t, x[None])[0]
        b = self._b
        if t >= self._recheck - 0.5 * b.sys.control_dt:        # Tracker._recheck of this loop
            self._recheck += b.chooser.recheck_s
            if not b.goal_piece[self._p] and b.holds(x[None], self._lookup(x))[0] and b.sys.admissible(x[None])[0]:
                self._p, self._x_prev, self._recheck, self._last_lookup, self._chosen, self._committed = \
                    -1, None, np.inf, -np.inf, False, False
        hold, t_imp = 0.0, np.nan
        if b.hybrid:
            if self._x_prev is not None:
                hold = max(t - self._t_prev, 0.0)
            if self._p >= 0 and b.sys.impact_detected(self._x_prev, x):
                if b.impact[self._p]:        # expected: the law restarts the clock at t_imp
                    t_imp = float(b.impact_time(self._x_prev[None], self._u_prev[None], self._t_prev, t)[0])
                else:
                    self._p = -1
            self._x_prev, self._t_prev = x.copy(), t
        if self._p < 0:
            self._enter(t, x)
        u = np.empty(self._m)
        lead, limit = b.feedforward_lead * hold, 1.0 + float(b.relookup_margin)
        self._p, self._offset, outside = self._step(t, x, self._p, self._offset, t_imp, limit, lead, u)
        if (outside and b.relookup and not self._committed and t - self._last_lookup >= b.relookup_period_s
                and not b.stay[self._p] and self._relook(t, x)):
            self._p, self._offset, _ = self._step(t, x, self._p, self._offset, np.nan, limit, lead, u)
        self._u_prev = u
        return u

    def _relook(self, t: float, x: np.ndarray) -> bool:
        """Pushed out of the funnel being tracked: take the one looked up if it holds the state
        (True), as BatchPolicy's re-look-up does."""
        b = self._b
        self._last_lookup = t
        r = self._lookup(x)
        if not b.holds(x[None], r)[0]:
            return False
        self._p, self._offset = int(b.fl.piece[r[0]]), float(b.fl.t[r[0]]) - t
        return True

    @property
    def piece(self) -> int:
        """Index of the piece being tracked (-1 before the first call)."""
        return self._p if self._step is not None else int(self._b.piece[0])
