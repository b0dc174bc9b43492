"""The tracking law's compiled paths (:mod:`lqrtree.kernels`), chosen once per tracker:

* the look-up of one state (the single-loop controller's entries and re-look-ups);
* a call on many loops: one compiled loop over them (kernels.batch_law; a walker's strikes seen
  compiled, its entries and re-look-ups numpy's);
* a walker's loops that never look up on their own (the verifiers' and entry's test rollouts):
  the whole rollout, impacts included, in one compiled loop.

Each runs the law's compiled implementation (:func:`lqrtree.kernels.policy.law`), tested against
the numpy :class:`~lqrtree.closedloop.tracking.Tracker` (tests/closedloop/test_kernels.py, tests/policy/test_policy.py);
None where numba is off or the system is not one the kernels compile.
"""
from __future__ import annotations

import numpy as np

from .. import kernels
from ..systems.base import System


class CompiledPaths:
    """The kernels one :class:`~lqrtree.closedloop.tracking.Tracker` runs, made for its chain."""

    def __init__(self, tr):
        self.tr = tr
        sys = tr.sys
        #: lookup_rows of one state compiled (kernels.lookup_kernel; None: numpy)
        self.row = kernels.lookup_kernel(tr)
        #: the chain's arrays for the compiled law (kernels.TrackingArrays), on a system with the
        #: base wrap and saturation (None: numpy)
        self.arrays = None
        if kernels.available() and type(sys).wrap is System.wrap and type(sys).saturate is System.saturate:
            self.arrays = kernels.TrackingArrays.of(tr)
        #: a walker's call: the strikes seen compiled (kernels.walker_seen_kernel), the entries
        #: numpy's, then kernels.batch_law
        self.seen = kernels.walker_seen_kernel(tr) if tr.hybrid and self.arrays is not None else None
        #: whether the tracker's calls run compiled (:meth:`call`)
        self.batched = self.arrays is not None and (not tr.hybrid or self.seen is not None)
        # a walker's loops that never look up on their own (the verifiers' and entry's test
        # rollouts): simulate runs them in one compiled loop (kernels.rollout)
        self.walker = None
        if tr.hybrid and not tr.relookup and tr.chooser is None and self.arrays is not None:
            self.walker = kernels.walker_rollout_kernel(tr, self.arrays)

    def step(self, t, x, p: int, offset: float, t_imp: float, limit: float, lead: float, u):
        """The law of one loop at one sample (kernels.control_one: the single-loop controller's
        call; ``arrays`` needed): its (piece, offset, outside) after it, the input into u."""
        return kernels.control_one(t, x, p, offset, t_imp, limit, lead, *self.arrays, u)

    # ---- batched calls ----------------------------------------------------------------------
    def compiled_call(self, t, X: np.ndarray, piece, offset, hand_over: bool = True, limit: float = np.inf,
                      t_imp=None, lead=None):
        """kernels.batch_law on these loops (all of them, or the ones re-entered; ``t_imp``:
        their expected strikes' instants, NaN or None for none; ``lead``: their feed-forward leads)."""
        B = len(X)
        t_imp = np.full(B, np.nan) if t_imp is None else t_imp
        lead = np.zeros(B) if lead is None else lead
        outside = np.empty(B, dtype=bool)
        u = kernels.batch_law(t, X, piece, offset, t_imp, lead, hand_over, limit, *self.arrays, outside)
        return u, outside

    def call(self, t, X: np.ndarray) -> np.ndarray:
        """The tracker's call by the compiled law (a tree without impacts, or a walker's)."""
        tr = self.tr
        new = tr.piece < 0
        t_imp = lead = None
        if tr.hybrid:
            t_imp, hold = self.seen(t, X, new)
            lead = tr.feedforward_lead * hold
        if new.any():
            tr._enter(new, t, X)
        u, outside = self.compiled_call(t, X, tr.piece, tr.offset, limit=1.0 + tr.relookup_margin,
                                        t_imp=t_imp, lead=lead)
        u = self.look_up_again(u, outside, t, X, lead)
        if tr.hybrid:
            tr.u_prev = u.copy()
        return u

    def look_up_again(self, u: np.ndarray, outside: np.ndarray, t, X: np.ndarray, lead=None) -> np.ndarray:
        """The inputs ``u`` of a compiled call with the loops that left their funnel looked up
        again (Tracker._reenter) and their inputs made on the funnel found."""
        tr = self.tr
        idx = tr._reenter(outside, t, X)
        if len(idx):
            u[idx] = self.compiled_call(t[idx], np.ascontiguousarray(X[idx]), tr.piece[idx], tr.offset[idx],
                                        hand_over=False, lead=None if lead is None else lead[idx])[0]
        return u

    # ---- whole rollouts ---------------------------------------------------------------------
    def rollout(self, x0: np.ndarray, duration: float, dt: float, t0: float = 0.0, stop_on_fall: bool = True):
        """``simulate``'s rollout of the tracker's loops, noise-free, by one compiled loop: the
        Rollout's fields, the loops' piece, clock and last sample updated as the numpy calls
        would; None where it does not apply (numba off, a loop not yet placed on a piece).  Loops
        that fell keep the state they fell at, as in numpy, but their piece and clock are not
        followed further."""
        tr = self.tr
        if self.walker is None or len(tr.piece) != len(x0) or (tr.piece < 0).any():
            return None
        c = np.ascontiguousarray
        piece, offset = c(tr.piece, dtype=np.int64).copy(), c(tr.offset, dtype=float).copy()
        x_prev, t_prev, u_prev = (c(tr.x_prev, dtype=float).copy(), c(tr.t_prev, dtype=float).copy(),
                                  c(tr.u_prev, dtype=float).copy())
        out = self.walker(x0, piece, offset, x_prev, t_prev, u_prev, t0, duration, dt,
                          tr.feedforward_lead, stop_on_fall)
        tr.piece, tr.offset, tr.x_prev, tr.t_prev, tr.u_prev = piece, offset, x_prev, t_prev, u_prev
        return out
