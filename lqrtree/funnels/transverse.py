"""The gait's funnel in transverse coordinates: V = x_perp' S_perp(tau) x_perp <= rho(tau).

A 3-D ellipsoid on every section of the cycle (:mod:`lqrtree.control.transverse`), so a state is
in the funnel at whatever phase it has: the walker ahead of or behind its clock is no error.  The
level is rho(tau) = c exp(-beta tau / T) over the step (falling, so that the jump back up to c at
the strike leaves room for the reset's nonlinearity), c and beta certified by the *sampling*
verifier on the true dynamics, saturation included:

1. flow: dV/dtau <= drho/dtau at ``directions`` points of every section's boundary ellipsoid
   (dV/dtau = (2 x_perp' S x_perp' + x_perp' S_tau x_perp tau') / tau', tau' > 0);
2. chart: z'f* - z_tau' (y - y*) > 0 on the whole ellipsoid (exact: the smallest value of a linear
   function over an ellipsoid), so that tau' > 0 and the phase is well defined inside;
3. admissible: no boundary point of a section before the last lies past the guard (a state there
   would strike before its section reaches the guard);
4. jump: the last section (the guard) mapped by the true reset lands in the first section's
   ellipsoid, V+ <= rho(0+), at its boundary points (all of which must be real strikes).

Sampled, not a proof between the points; the rollouts of :func:`transverse_rollout_check`
falsify it independently, and ``lqrtree evaluate`` publishes how states inside it fare.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..control.transverse import TransverseFrame, TransverseLQR, closed_loop_form
from ..funnel import boundary_points, unit_directions
from ..systems.base import System


@dataclass
class TransverseFunnel:
    """The certified funnel around a cycle: the transverse LQR and its level on the grid."""

    lqr: TransverseLQR       #: the gains
    S: np.ndarray            #: (G, n-1, n-1) the funnel's form (closed_loop_form)
    Sdot: np.ndarray         #: (G, n-1, n-1) its derivative in tau
    rho: np.ndarray          #: (G,)
    info: dict

    @property
    def frame(self) -> TransverseFrame:
        return self.lqr.frame

    def evaluate(self, X: np.ndarray, guess: np.ndarray | None = None):
        """(V, rho, tau, found) of states X: V at each state's phase and the level there."""
        fr = self.frame
        tau, found = fr.phase(X, guess)
        tc = np.clip(tau, fr.t[0], fr.t[-1])
        xp = fr.coordinates(np.atleast_2d(X), tc)
        i0, a = self.rows(tc)
        S = (1 - a)[:, None, None] * self.S[i0] + a[:, None, None] * self.S[i0 + 1]
        rho = (1 - a) * self.rho[i0] + a * self.rho[i0 + 1]
        V = np.einsum("bi,bij,bj->b", xp, S, xp)
        return V, rho, tau, found

    def rows(self, tau: np.ndarray):
        fr = self.frame
        g = (tau - fr.t[0]) / fr.h
        i0 = np.clip(np.floor(g).astype(int), 0, len(fr.t) - 2)
        return i0, np.clip(g - i0, 0.0, 1.0)

    def contains(self, sys: System, X: np.ndarray) -> np.ndarray:
        """States inside the funnel (a section crosses near them, V <= rho there, admissible)."""
        X = np.atleast_2d(np.asarray(X, float))
        V, rho, tau, found = self.evaluate(X)
        fr = self.frame
        inside = found & (tau >= fr.t[0]) & (tau <= fr.t[-1]) & (V <= rho)
        return inside & sys.admissible(X) & (fr.chart_margin(X, np.clip(tau, fr.t[0], fr.t[-1])) > 0)

    def control(self, sys: System, X: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """u = sat(u*(tau) - K_perp(tau) x_perp) at the states' phases."""
        fr = self.frame
        tc = np.clip(tau, fr.t[0], fr.t[-1])
        xp = fr.coordinates(X, tc)
        i0, a = self.rows(tc)
        K = (1 - a)[:, None, None] * self.lqr.K[i0] + a[:, None, None] * self.lqr.K[i0 + 1]
        u0 = (1 - a)[:, None] * fr.u0[i0] + a[:, None] * fr.u0[i0 + 1]
        return sys.saturate(u0 - np.einsum("bij,bj->bi", K, xp))


def _flow_rates(sys: System, L: TransverseLQR, S: np.ndarray, Sdot: np.ndarray, k: int, xp: np.ndarray):
    """(dV/dtau, tau') at transverse points xp (B, n-1) of section k under the transverse law."""
    fr = L.frame
    D = fr.D
    Pi, Pid, z, zd = fr.Pi[k], fr.Pid[k], fr.z[k], fr.zd[k]
    dy = xp @ Pi                                        # (B, n) in the section
    X = fr.x0[k] + D * dy
    u = sys.saturate(fr.u0[k] - xp @ L.K[k].T)
    yd = sys.f(X, u) / D
    fy = fr.xd0[k] / D
    taud = (yd @ z) / (z @ fy - dy @ zd)
    xpd = (dy @ Pid.T) * taud[:, None] + (yd - fy * taud[:, None]) @ Pi.T
    Vd = 2 * np.einsum("bi,ij,bj->b", xp, S[k], xpd) + np.einsum("bi,ij,bj->b", xp, Sdot[k], xp) * taud
    return Vd / taud, taud


def _chart_ok(fr: TransverseFrame, S: np.ndarray, rho: float, k: int) -> bool:
    """min over {x_perp' S x_perp <= rho} of z'f* - z_tau' Pi' x_perp > 0."""
    c = fr.Pi[k] @ fr.zd[k]
    return float(fr.z[k] @ (fr.xd0[k] / fr.D)) > np.sqrt(rho * c @ np.linalg.solve(S, c))


def level_ok(sys: System, L: TransverseLQR, S: np.ndarray, Sdot: np.ndarray, c: float, beta: float,
             dirs: np.ndarray) -> tuple[bool, str]:
    """All four conditions of the module docstring at level c, decay beta; (ok, first failure)."""
    fr = L.frame
    G = len(fr.t)
    T = fr.period
    rho = c * np.exp(-beta * (fr.t - fr.t[0]) / T)
    drho = -beta / T * rho
    for k in range(G):
        if not _chart_ok(fr, S[k], rho[k], k):
            return False, f"chart at section {k}"
        xp = boundary_points(S[k], rho[k], dirs)
        X = fr.x0[k] + fr.D * (xp @ fr.Pi[k])
        if k < G - 1 and not np.all(sys.admissible(X)):
            return False, f"past the guard at section {k}"
        dV, taud = _flow_rates(sys, L, S, Sdot, k, xp)
        if np.any(taud <= 0) or np.any(dV > drho[k]):
            return False, f"flow at section {k}"
    # the jump: the guard section's boundary through the true reset into the first section
    xp = boundary_points(S[-1], rho[-1], dirs)
    X = fr.x0[-1] + fr.D * (xp @ fr.Pi[-1])
    if not np.all(sys.guard_active(X)):
        return False, "a guard-section state that is no strike"
    Xp = sys.reset(X)
    fun = TransverseFunnel(L, S, Sdot, rho, {})
    V, r, tau, found = fun.evaluate(Xp, guess=np.full(len(Xp), fr.t[0]))
    if not np.all(found) or np.any(np.abs(tau - fr.t[0]) > fr.h) or np.any(V > rho[0]):
        return False, "jump"
    return True, ""


def certify(sys: System, L: TransverseLQR, rng: np.random.Generator, form=None, directions: int = 200,
            betas: tuple[float, ...] = (0.0, 0.1, 0.3, 0.7), c_max: float = 100.0,
            steps: int = 30) -> TransverseFunnel:
    """The largest certified c (bisection in log c) for each decay beta; the funnel with the
    largest mean level rho over the step.  Raises RuntimeError if no level passes."""
    S, Sdot = closed_loop_form(L) if form is None else form
    n1 = S.shape[1]
    dirs = unit_directions(n1, directions, rng)[2 * n1:]
    dirs = np.concatenate([np.eye(n1), -np.eye(n1), dirs])
    best, tried = None, []
    for beta in betas:
        lo, hi = np.log(c_max) - 12 * np.log(10), np.log(c_max)
        if level_ok(sys, L, S, Sdot, float(np.exp(hi)), beta, dirs)[0]:
            lo = hi
        elif not level_ok(sys, L, S, Sdot, float(np.exp(lo)), beta, dirs)[0]:
            tried.append({"beta": beta, "level": 0.0})
            continue
        else:
            for _ in range(steps):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if level_ok(sys, L, S, Sdot, float(np.exp(mid)), beta, dirs)[0] else (lo, mid)
        c = float(np.exp(lo))
        why = level_ok(sys, L, S, Sdot, float(np.exp(hi)), beta, dirs)[1] if hi > lo else ""
        mean = c * (1 - np.exp(-beta)) / beta if beta > 0 else c
        tried.append({"beta": beta, "level": c, "mean_level": mean, "limited_by": why})
        if best is None or mean > best[2]:
            best = (c, beta, mean)
    if best is None:
        raise RuntimeError("no level of the transverse funnel passes the sampling conditions")
    c, beta, _ = best
    fr = L.frame
    rho = c * np.exp(-beta * (fr.t - fr.t[0]) / fr.period)
    return TransverseFunnel(L, S, Sdot, rho, {"verifier": "sampling (transverse)", "level": c, "beta": beta,
                                     "directions": int(len(dirs)), "tried": tried})


def gait_funnel(sys: System, sol, rng: np.random.Generator, decay: float = 1.0,
                **certify_options) -> TransverseFunnel:
    """The transverse funnel of a walker's gait ``sol`` (a GridSolution of one step): sections and
    the periodic transverse Riccati on the collocated cycle, the closed loop's own periodic orbit
    (:func:`~lqrtree.control.transverse.closed_loop_cycle`), sections and Riccati again around it,
    the shifted Lyapunov form, and the sampling certificate."""
    from ..control.transverse import closed_loop_cycle, frame_for_cycle, periodic_transverse_lqr
    L0 = periodic_transverse_lqr(sys, frame_for_cycle(sys, sol))
    orbit = closed_loop_cycle(sys, L0)
    L = periodic_transverse_lqr(sys, frame_for_cycle(sys, orbit))
    fun = certify(sys, L, rng, form=closed_loop_form(L, decay), **certify_options)
    fun.info.update(decay=decay, floquet_moduli=L.info["floquet_moduli"],
                    chart_radius_min=L.info["chart_radius_min"], period_s=L.frame.period)
    return fun
