"""The ``sos`` verifier's branch funnel: levels certified at sampled times and interpolated between
them (see :mod:`lqrtree.funnels.sos`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...control import GridSolution
from ...stopping import NEVER, StopCondition
from ...systems.base import System
from ..certificate import Branch, Certificate
from ..hybrid import through_strikes
from .sdp import (SosFailure, Sdp, chain_cached, exponents, gram_map, gram_times_fixed, linear_poly,
                  space, squared_norm, times_fixed)
from .jump import sos_jump_ok
from .taylor import input_forms, modes, region_constraints, taylor_closed_loop, vdot_coeffs, whiten


@dataclass
class _KnotModel:
    """Everything the level program at one sampled time needs, built once."""

    T: np.ndarray
    forms: list
    vdot: dict = field(default_factory=dict)       # mode -> (deg+1, ncoef) homogeneous parts


class _FunnelProgram:
    def __init__(self, sys: System, sol: GridSolution, opt):
        self.sys, self.sol = sys, sol
        self.deg = int(opt.sos.taylor_degree)
        self.sat = opt.sos.saturation
        self.lam_deg = int(opt.sos.multiplier_degree)
        vdeg = self.deg + 1
        D = max(vdeg, self.lam_deg + 2)
        self.D = D + (D % 2)
        self.n = sys.n
        self.chain = chain_cached(opt.sos.solver)
        self.models: dict[int, _KnotModel] = {}
        n, D = self.n, self.D
        self.Gm, self.s = gram_map(n, 0, D // 2, D)
        self.sdeg = (D - 2) // 2
        sph = squared_norm(n, D)                        # w'w - 1
        sph[0] = -1.0
        self.Mlam = times_fixed(sph, 2, n, 0, self.lam_deg, D)
        self.nlam = len(exponents(n, 0, self.lam_deg))
        self.degs = np.arange(1, vdeg + 1)
        self.last_reason = ""

    def model(self, k: int) -> _KnotModel:
        mdl = self.models.get(k)
        if mdl is None:
            sol = self.sol
            T = whiten(sol.S[k])
            mdl = self.models[k] = _KnotModel(T, input_forms(self.sys, sol.u0[k], sol.K[k], T))
        return mdl

    def _vdot(self, k: int, mode) -> np.ndarray:
        mdl = self.model(k)
        c = mdl.vdot.get(mode)
        if c is None:
            sol = self.sol
            F = taylor_closed_loop(self.sys, sol.x0[k], sol.u0[k], sol.K[k], mode, self.deg)
            c = mdl.vdot[mode] = np.stack(vdot_coeffs(F, sol.S[k], sol.Sdot[k], sol.xd0[k],
                                                       mdl.T, self.D))
        return c

    def max_vdot(self, k: int, rho: float) -> float:
        """Certified upper bound on max Vdot over {V = rho} at grid index k (inf: not certified)."""
        mdl = self.model(k)
        r = math.sqrt(rho)
        scale = r ** self.degs
        sdp = Sdp()
        gam = sdp.free(1)
        sdp.cost[gam] = np.array([1.0])
        n, D = self.n, self.D
        one = np.zeros(len(space(n, D))); one[0] = 1.0
        count = 0
        for mode in modes(self.sys.m, self.sat):
            gl = region_constraints(self.sys, mdl.forms, r, mode)
            if gl is None:
                continue
            if gl and self.sat == "slab":
                self.last_reason = "the boundary leaves the unsaturated slab"
                return np.inf
            count += 1
            vd = scale @ self._vdot(k, mode)
            lam = sdp.free(self.nlam)
            Q = sdp.gram(self.s)
            blocks = {gam: one[:, None], lam: self.Mlam, Q: -self.Gm}
            for c0, a in gl:
                # g in w at level rho: c0 / r + a' w  (c0, a normalised by |a|; w on the unit sphere)
                g = linear_poly(c0 / r, a, 1)
                sig = sdp.gram(len(exponents(n, 0, self.sdeg)))
                blocks[sig] = -gram_times_fixed(g, 1, n, 0, self.sdeg, D)
            sdp.equal(blocks, vd)
        if count == 0:   # pragma: no cover - the unsaturated region always meets a small ball
            return np.inf
        z, why = sdp.solve(self.chain, gam)
        if z is None:
            self.last_reason = why or "solver failed"
            return np.inf
        return float(z[0])


def _knots(G: int, stride: int) -> list[int]:
    stride = max(1, int(stride))
    ks = list(range(0, G, stride))
    if ks[-1] != G - 1:
        ks.append(G - 1)
    return ks


@dataclass
class _Interval:
    """One interval [t_k, t_k + h] of the level search, ending at level r1 with far-end Vdot
    bound m1; the nominal's defects inside it at relative times ``tau`` (dn = sqrt(e'Se) > 0).
    Levels are searched in x = log rho_k."""

    prog: "_FunnelProgram"
    k: int
    h: float
    r1: float
    m1: float
    expo: bool                   #: exponential interpolation of rho (else linear)
    tau: np.ndarray
    dn: np.ndarray

    def __post_init__(self):
        self.log_r1 = math.log(self.r1)

    def need(self, x, mv):
        """required rhodot (or rate c, exponential) at rho_k = e^x given its Vdot bound mv."""
        r = math.exp(x)
        tau, dn = self.tau, self.dn
        if self.expo:
            lev = np.exp(x + tau * (self.log_r1 - x))
            dr = float(np.max(2 * dn / np.sqrt(lev))) if len(dn) else 0.0
            return max(mv / r, self.m1 / self.r1) + dr
        lev = r + tau * (self.r1 - r)
        dr = float(np.max(2 * dn * np.sqrt(lev))) if len(dn) else 0.0
        return max(mv, self.m1) + dr

    def psi(self, x):
        """required minus available rhodot at rho_k = e^x (<= 0: certified), the Vdot bound
        there and the requirement."""
        r = math.exp(x)
        mv = self.prog.max_vdot(self.k, r)
        req = self.need(x, mv)
        avail = (self.log_r1 - x) / self.h if self.expo else (self.r1 - r) / self.h
        return req - avail, mv, req

    def fixed_point(self, x, req):
        """The level at which the available rhodot would equal this requirement."""
        if self.expo:
            return self.log_r1 - self.h * req
        y = self.r1 - self.h * req
        return math.log(y) if y > 0 else x - math.log(4.0)


def _level_search(prog: "_FunnelProgram", k: int, h: float, r1: float, m1: float, opt,
                  tau: np.ndarray | None = None, dn: np.ndarray | None = None):
    """Largest certified rho_k for the interval [t_k, t_k + h] that ends at level r1, whose
    far-end bound on Vdot is m1.

    Interpolation "exponential": rho(t) = rho_k (r1/rho_k)^((t - t_k)/h), rhodot = c rho with
    c = ln(r1/rho_k)/h; "linear": rhodot = (r1 - rho_k)/h.  Both ends must satisfy
    Vdot <= rhodot on V = rho.  The nominal's defect e = f(x0, u0) - xd0 at the grid points
    inside the interval (relative times ``tau``, dn = sqrt(e'Se)) adds |2 z'S e| <= 2 sqrt(rho) dn
    at the level rho(t_j) there, on top of the larger of the two ends' bounds.
    Returns (rho_k, its Vdot bound) or (None, reason)."""
    tol = float(opt.sos.rel_tol)
    steps = int(opt.sos.search_steps)
    growth = float(opt.growth)
    floor = float(opt.rho_floor)
    expo = opt.sos.interpolation != "linear"
    if tau is None or dn is None or not np.any(dn > 0):
        tau, dn = np.zeros(0), np.zeros(0)
    else:
        keep = dn > 0
        tau, dn = tau[keep], dn[keep]
    t_k = prog.sol.t[k]
    # far end alone: Vdot(t_k+1) <= rhodot(t_k+1)
    cap = r1 * math.exp(-h * m1 / r1) if expo else r1 - h * m1
    cap = min(cap, growth * r1)
    if not cap > floor:
        return None, (f"Vdot > rhodot at t={t_k + h:.3f} for every rho(t={t_k:.3f})"
                      f" (max Vdot on the boundary {m1:.3g}, rho={r1:.3g})")
    iv = _Interval(prog, k, h, r1, m1, expo, tau, dn)
    x_hi = math.log(cap)
    p_hi, m_hi, req_hi = iv.psi(x_hi)
    if p_hi <= 0:
        return cap, m_hi
    lo, hi = _descend(iv, x_hi, p_hi, req_hi, tol, steps, math.log(floor))
    if lo is None:
        return None, (f"no level certified at t={t_k:.3f} down to {floor:g} "
                      f"({prog.last_reason or 'Vdot > rhodot'})")
    return _refine(iv, lo, hi, tol, steps)


def _descend(iv: _Interval, x_hi: float, p_hi: float, req_hi: float, tol: float, steps: int,
             x_floor: float):
    """Step 1 of the level search, from the uncertified x_hi down: fixed-point steps, then
    geometric ones, until a level is certified.  Returns ((x, psi, Vdot bound) of the certified
    level or None, (x, psi) of the lowest uncertified one)."""
    x, md = x_hi, req_hi
    for it in range(steps + 8):
        if np.isfinite(md):
            xn = min(iv.fixed_point(x, md), x - math.log(1.0 + tol))
            if it >= 3:                  # slow convergence: at least halve
                xn = min(xn, x - math.log(2.0))
        else:
            xn = x - math.log(4.0)       # program failed: shrink
        if xn < x_floor:
            break
        px, mx, mdx = iv.psi(xn)
        if px <= 0:
            return (xn, px, mx), (x_hi, p_hi)
        x, md = xn, mdx
        x_hi, p_hi = xn, px
    return None, (x_hi, p_hi)


def _refine(iv: _Interval, lo: tuple, hi: tuple, tol: float, steps: int):
    """Step 2 of the level search: Illinois regula falsi in log rho inside the bracket from the
    certified ``lo`` = (x, psi, Vdot bound) to the uncertified ``hi`` = (x, psi), to a relative
    ``tol``.  Returns (rho_k, its Vdot bound)."""
    (x_lo, p_lo, m_lo), (x_hi, p_hi) = lo, hi
    side = 0
    for _ in range(steps):
        if x_hi - x_lo <= math.log(1.0 + tol):
            break
        if np.isfinite(p_hi):
            xn = (x_lo * p_hi - x_hi * p_lo) / (p_hi - p_lo)
            w = x_hi - x_lo
            xn = min(max(xn, x_lo + 0.05 * w), x_hi - 0.05 * w)
        else:
            xn = 0.5 * (x_lo + x_hi)
        px, mx, _ = iv.psi(xn)
        if px <= 0:
            x_lo, p_lo, m_lo = xn, px, mx
            if side == -1 and np.isfinite(p_hi):
                p_hi *= 0.5
            side = -1
        else:
            x_hi, p_hi = xn, px
            if side == 1:
                p_lo *= 0.5
            side = 1
    return math.exp(x_lo), m_lo


def sos_rho(sys: System, sol: GridSolution, rho_final: float, opt, rng=None,
            stop: StopCondition = NEVER) -> np.ndarray:
    """Funnel levels rho (G,) on the branch grid, rho[-1] = rho_final, certified by SOS programs at
    the sampled times (every ``sos.time_stride``-th grid point; an interval that cannot be
    certified is split, down to single grid steps) and interpolated in between
    (``sos.interpolation``: exponential, i.e. linear in log rho, or linear).

    Raises :class:`SosFailure` when no positive level can be certified, or when ``stop``
    holds between sampled times (a build out of time or interrupted)."""
    G = len(sol.t)
    if not rho_final > 0:
        raise SosFailure(f"end-set level {rho_final!r} is not positive")
    prog = _FunnelProgram(sys, sol, opt)
    regular = _knots(G, opt.sos.time_stride)
    b = G - 1
    r_b = float(rho_final)
    m_b = prog.max_vdot(b, r_b)
    if not np.isfinite(m_b):
        raise SosFailure(f"end set not certified at t={sol.t[-1]:.3f} ({prog.last_reason})")
    # defect of the nominal at the grid points between the sampled times (zero at collocation
    # knots and midpoints, not in between): |2 z'S e| <= 2 sqrt(rho) sqrt(e'Se) on V = rho
    if opt.sos.defect_margin:
        e = np.asarray(sys.f(sol.x0, sol.u0), float) - sol.xd0
        dn = np.sqrt(np.maximum(np.einsum("gi,gij,gj->g", e, sol.S, e), 0.0))
    else:
        dn = np.zeros(G)
    ks, rs = [b], [r_b]
    while b > 0:
        if stop():
            raise SosFailure("stopped (the build's time is up or it was interrupted)")
        a = max(k for k in regular if k < b)
        while True:
            h = sol.t[b] - sol.t[a]
            r_a, m_a = _level_search(prog, a, h, r_b, m_b, opt,
                                     (sol.t[a + 1:b] - sol.t[a]) / h, dn[a + 1:b])
            if r_a is not None:
                break
            if b - a <= 1:
                raise SosFailure(m_a)
            a = b - (b - a) // 2             # split the interval and try the shorter one
        ks.append(a)
        rs.append(r_a)
        b, r_b, m_b = a, r_a, m_a
    ks, rs = np.array(ks[::-1]), np.array(rs[::-1])
    if opt.sos.interpolation == "linear":
        rho = np.interp(sol.t, sol.t[ks], rs)
    else:
        rho = np.exp(np.interp(sol.t, sol.t[ks], np.log(rs)))
    rho[-1] = rho_final
    return rho


def sos_certificate(branch: Branch) -> Certificate:
    """The ``sos`` certifier's levels: :func:`sos_rho` on each piece and, through a strike, the SoS
    jump condition (:func:`lqrtree.funnels.sos.jump.sos_jump_ok`) before the rollouts through the
    real strike (:func:`lqrtree.funnels.hybrid.through_strikes`)."""
    return through_strikes(branch, "sos", sos_rho, sos_jump_ok)
