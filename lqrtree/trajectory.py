"""Nominal trajectories: cubic-Hermite states and first-order-hold inputs on knots.

The interpolation matches the Hermite-Simpson transcription used by :mod:`lqrtree.trajopt`
(cubic state between knots with the dynamics as end slopes, linear input), so what the optimiser
certified is what the controller tracks.  A hybrid trajectory is a list of such segments joined by
impacts: segment k+1 starts at the reset of segment k's last state, at the same time.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Segment:
    """One continuous piece: knots ``t`` (N,), states ``x`` (N, n), inputs ``u`` (N, m),
    state slopes ``xdot`` (N, n) = f(x, u) at the knots."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xdot: np.ndarray

    @property
    def t0(self) -> float:
        return float(self.t[0])

    @property
    def tf(self) -> float:
        return float(self.t[-1])

    def __call__(self, tq: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """States and inputs at times ``tq`` (clamped to the segment)."""
        tq = np.clip(np.asarray(tq, dtype=float), self.t[0], self.t[-1])
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, len(self.t) - 2)
        h = self.t[k + 1] - self.t[k]
        s = ((tq - self.t[k]) / h)[..., None]
        x0, x1 = self.x[k], self.x[k + 1]
        d0, d1 = self.xdot[k] * h[..., None], self.xdot[k + 1] * h[..., None]
        s2, s3 = s * s, s * s * s
        x = ((2 * s3 - 3 * s2 + 1) * x0 + (s3 - 2 * s2 + s) * d0
             + (-2 * s3 + 3 * s2) * x1 + (s3 - s2) * d1)
        u = (1 - s) * self.u[k] + s * self.u[k + 1]
        return x, u

    def derivative(self, tq: np.ndarray | float) -> np.ndarray:
        """d/dt of the interpolated state (the nominal's own velocity, not f)."""
        tq = np.clip(np.asarray(tq, dtype=float), self.t[0], self.t[-1])
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, len(self.t) - 2)
        h = (self.t[k + 1] - self.t[k])[..., None]
        s = (tq - self.t[k])[..., None] / h
        x0, x1 = self.x[k], self.x[k + 1]
        d0, d1 = self.xdot[k] * h, self.xdot[k + 1] * h
        s2 = s * s
        return ((6 * s2 - 6 * s) * x0 + (3 * s2 - 4 * s + 1) * d0
                + (-6 * s2 + 6 * s) * x1 + (3 * s2 - 2 * s) * d1) / h

    def shifted(self, dt: float) -> "Segment":
        return Segment(self.t + dt, self.x, self.u, self.xdot)


@dataclass
class Trajectory:
    """A (possibly hybrid) nominal: segments in time order, an impact between consecutive ones."""

    segments: list[Segment]

    @property
    def t0(self) -> float:
        return self.segments[0].t0

    @property
    def tf(self) -> float:
        return self.segments[-1].tf

    @property
    def duration(self) -> float:
        return self.tf - self.t0

    @property
    def x_start(self) -> np.ndarray:
        return self.segments[0].x[0]

    @property
    def x_end(self) -> np.ndarray:
        return self.segments[-1].x[-1]

    def cost(self, R: np.ndarray) -> float:
        """Trapezoidal integral of u^T R u over all segments."""
        total = 0.0
        for seg in self.segments:
            q = np.einsum("ki,ij,kj->k", seg.u, R, seg.u)
            total += float(np.sum(0.5 * (q[1:] + q[:-1]) * np.diff(seg.t)))
        return total


def hermite_rows(x0: np.ndarray, xd0: np.ndarray, i0, i1, a, h):
    """Nominal state between grid rows by cubic Hermite interpolation (the rows' states and
    velocities): linear interpolation errs by ~h^2 |x''| / 8, which a walker's thin funnels (S up
    to 1e5) would read as leaving the funnel."""
    a = np.asarray(a, float)[..., None]
    h = np.asarray(h, float)[..., None]
    h00, h10 = 2 * a**3 - 3 * a**2 + 1, a**3 - 2 * a**2 + a
    h01, h11 = -2 * a**3 + 3 * a**2, a**3 - a**2
    return h00 * x0[i0] + h10 * h * xd0[i0] + h01 * x0[i1] + h11 * h * xd0[i1]
