"""The tracking law's compiled paths (:mod:`lqrtree.kernels`), chosen once per tracker:

* the look-up of one state (the single-loop controller's entries and re-look-ups);
* trees without impacts (the cart-pole's): a call is one compiled loop over the closed loops, and
  a noise-free rollout one compiled loop between the rare steps at which a loop looks up again
  (numpy's rest of that step: :meth:`CompiledPaths.look_up_again`);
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
from .simulation import freeze_falls, rk4_held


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
        # trees without impacts: a call is one compiled loop over the closed loops (kernels.batch_law)
        self.fixed_point = None if tr.hybrid else self.arrays
        #: the whole noise-free rollout of such a tree, compiled (kernels.fixed_point_rollout_kernel)
        self.fixed_point_run = (kernels.fixed_point_rollout_kernel(sys) if self.fixed_point is not None else None)
        # a walker's loops that never look up on their own (the verifiers' and entry's test
        # rollouts): simulate runs them in one compiled loop (kernels.rollout)
        self.walker = None
        if tr.hybrid and not tr.relookup and tr.chooser is None and self.arrays is not None:
            self.walker = kernels.walker_rollout_kernel(tr, self.arrays)

    def step(self, t, x, p: int, offset: float, t_imp: float, limit: float, lead: float, u):
        """The law of one loop at one sample (kernels.control_one: the single-loop controller's
        call; ``arrays`` needed): its (piece, offset, outside) after it, the input into u."""
        return kernels.control_one(t, x, p, offset, t_imp, limit, lead, *self.arrays, u)

    # ---- trees without impacts --------------------------------------------------------------
    def compiled_call(self, t, X: np.ndarray, piece, offset, hand_over: bool = True, limit: float = np.inf):
        """kernels.batch_law on these loops (all of them, or the ones re-entered)."""
        outside = np.empty(len(X), dtype=bool)
        u = kernels.batch_law(t, X, piece, offset, hand_over, limit, *self.fixed_point, outside)
        return u, outside

    def call_fixed_point(self, t, X: np.ndarray) -> np.ndarray:
        """The tracker's call on a tree without impacts, by the compiled loop."""
        tr = self.tr
        new = tr.piece < 0
        if new.any():
            tr._enter(new, t, X)
        u, outside = self.compiled_call(t, X, tr.piece, tr.offset, limit=1.0 + tr.relookup_margin)
        return self.look_up_again(u, outside, t, X)

    def look_up_again(self, u: np.ndarray, outside: np.ndarray, t, X: np.ndarray) -> np.ndarray:
        """The inputs ``u`` of a compiled call with the loops that left their funnel looked up
        again (Tracker._reenter) and their inputs made on the funnel found."""
        tr = self.tr
        idx = tr._reenter(outside, t, X)
        if len(idx):
            u[idx] = self.compiled_call(t[idx], np.ascontiguousarray(X[idx]), tr.piece[idx],
                                        tr.offset[idx], hand_over=False)[0]
        return u

    # ---- whole rollouts ---------------------------------------------------------------------
    def rollout(self, x0: np.ndarray, duration: float, dt: float, t0: float = 0.0, stop_on_fall: bool = True):
        """``simulate``'s rollout of the tracker's loops, noise-free, by one compiled loop: the
        Rollout's fields, the loops' piece, clock and last sample updated as the numpy calls
        would; None where it does not apply (numba off, a loop not yet placed on a piece).  Loops
        that fell keep the state they fell at, as in numpy, but their piece and clock are not
        followed further."""
        tr = self.tr
        if self.walker is None and self.fixed_point_run is not None and len(tr.piece) == len(x0):
            return self._fixed_point_rollout(x0, duration, dt, t0, stop_on_fall)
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

    def _fixed_point_rollout(self, x0: np.ndarray, duration: float, dt: float, t0: float, stop_on_fall: bool):
        """:meth:`rollout` of a tree without impacts: the compiled loop
        (kernels.fixed_point_rollout_kernel) between the steps at which a loop looks up again,
        those steps by numpy's rest (:meth:`look_up_again`) and simulate's step."""
        tr = self.tr
        B, n, m = len(x0), tr.sys.n, tr.sys.m
        steps = int(round(duration / dt))
        T = t0 + dt * np.arange(steps + 1)
        xs = np.empty((B, steps + 1, n))
        us = np.zeros((B, steps + 1, m))
        xs[:, 0] = x0
        fallen = np.zeros(B, dtype=bool)
        tr.piece = np.ascontiguousarray(tr.piece, dtype=np.int64)
        tr.offset = np.ascontiguousarray(tr.offset, dtype=float)
        new = tr.piece < 0
        if steps and new.any():                      # the first call's entry
            tr._enter(new, np.full(B, T[0]), np.ascontiguousarray(xs[:, 0]))
        tr.last_lookup = np.ascontiguousarray(tr.last_lookup, dtype=float)   # updated in place
        tr.committed = np.ascontiguousarray(tr.committed, dtype=bool)
        limit = 1.0 + tr.relookup_margin
        k = 0
        while k < steps:
            k, u, outside = self.fixed_point_run(
                k, steps, dt, T, xs, us, fallen, stop_on_fall, tr.piece, tr.offset,
                tr.relookup, tr.last_lookup, tr.relookup_period_s, tr.stay, tr.committed,
                limit, *self.fixed_point)
            if k >= steps:
                break
            t, X = np.full(B, T[k]), np.ascontiguousarray(xs[:, k])
            us[:, k] = u = self.look_up_again(u, outside, t, X)
            xs[:, k + 1] = freeze_falls(tr.sys, rk4_held(tr.sys, X, u, dt), xs[:, k], fallen, stop_on_fall)
            k += 1
        us[:, -1] = us[:, -2] if steps else 0.0
        return T, xs, us, np.zeros(B, dtype=int), fallen, [[] for _ in range(B)]
