"""Funnels through an impact (hybrid systems): the pre-impact piece's level is the largest whose
funnel, run through the real strike, lands in the post-impact one (:func:`hybrid_rho`); a branch's
levels piece by piece backwards through its strikes (:func:`through_strikes`), the composition the
level certifiers use."""
from __future__ import annotations

import numpy as np

from ..closedloop.chain import Chain
from ..closedloop.tracking import Tracker
from ..control import GridSolution
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .certificate import Branch, Certificate, Stats
from .geometry import boundary_points, ellipsoid_samples, unit_directions
from .options import VerifierOptions


def impact_window_ok(sys: System, A: GridSolution, rhoA: np.ndarray, B: GridSolution, rhoB: np.ndarray,
                     opt: VerifierOptions, rng: np.random.Generator) -> bool:
    """States of A's funnel shortly before its impact, run through the real impact (guard found by
    root-finding, the reset map) under the tree controller's own impact handling, must lie in B's
    funnel afterwards.  A is B for a limit cycle.  The V̇ conditions cannot speak for this part:
    off-nominal states strike early or late, and the reset is nonlinear."""
    cycle = A is B
    mini = Chain.loop(sys, A, rhoA) if cycle else Chain.strike(sys, A, rhoA, B, rhoB)
    GA, GB = len(A.t), len(B.t)
    h = A.t[1] - A.t[0]
    w_pre = max(2, int(round(opt.impact_window * (GA - 1))))
    w_post = max(1, min(int(round(opt.impact_window * (GB - 1))), GB - 2))
    fl = mini.flat()
    pol = Tracker(mini)                          # made once, run from each start time below
    for k0 in sorted({GA - 1 - w_pre, GA - 1 - w_pre // 2, GA - 2}):
        if k0 < 0 or rhoA[k0] <= 0:
            return False
        M = opt.impact_samples
        X = A.x0[k0] + np.concatenate([
            ellipsoid_samples(A.S[k0], rhoA[k0], M // 2, rng),
            boundary_points(A.S[k0], rhoA[k0], unit_directions(sys.n, M - M // 2 - 2 * sys.n, rng))])
        X = X[sys.admissible(X)]          # a foot below the ground is no state to certify
        duration = (GA - 1 - k0 + w_post) * h
        dt = min(sys.control_dt, h)
        steps = max(1, int(np.ceil(duration / dt)))
        roll = pol.run(X, np.full(len(X), fl.offsets[0] + k0), steps * dt, dt)
        xe = roll.x[:, -1]
        # where each closed loop stands on its own clock after the run
        pol(roll.t[-1], xe)
        tau = roll.t[-1] + pol.offset
        i0, i1, a = pol.rows_at(tau)
        x0 = (1 - a[:, None]) * fl.x0[i0] + a[:, None] * fl.x0[i1]
        d = sys.wrap(xe - x0)
        V = np.einsum("bi,bij,bj->b", d, fl.form[i0], d)
        rho = (1 - a) * fl.rho[i0] + a * fl.rho[i1]
        struck = roll.impacts >= 1
        ok = struck & ~roll.fallen & (V <= rho)
        if not cycle:
            ok &= pol.piece == 1
        if not ok.all():
            return False
    return True


def hybrid_rho(sys: System, A: GridSolution, B: GridSolution, rhoB: np.ndarray | None,
               opt: VerifierOptions, rng: np.random.Generator, c_range: tuple[float, float],
               piece_rho, jump_ok=None, stop: StopCondition = NEVER) -> np.ndarray:
    """rho on the pre-impact piece A: the largest end level c (bisection in log c) whose funnel,
    found backwards within the mode by ``piece_rho(A, c)`` (the certifier's level), passes the
    impact check into B's funnel.
    ``rhoB=None`` means a limit cycle (B is A and its funnel is the one being sized).
    ``jump_ok(sys, A, rhoA, B, rhoB, opt)``: the certifier's own jump condition, checked first
    (the ``sos`` certifier's: :func:`lqrtree.funnels.sos.jump.sos_jump_ok`); the rollouts through
    the real strike then guard what it does not cover (strikes later than the nominal's).
    Raises :class:`lqrtree.stopping.Stopped` between levels once ``stop`` holds."""
    lo, hi = np.log(c_range[0]), np.log(c_range[1])
    best = None

    def ok(c):
        stop.check()
        try:
            rA = piece_rho(A, c)
        except RuntimeError:             # e.g. an SoS program that certifies nothing at this c
            return None
        if not rA[0] > opt.rho_floor:
            return None
        if jump_ok is not None and not jump_ok(sys, A, rA, B, rA if rhoB is None else rhoB, opt):
            return None
        return rA if impact_window_ok(sys, A, rA, B, rA if rhoB is None else rhoB, opt, rng) else None

    r = ok(np.exp(hi))
    if r is not None:
        return r
    for _ in range(opt.level_bisection_steps):
        mid = 0.5 * (lo + hi)
        r = ok(np.exp(mid))
        if r is not None:
            lo, best = mid, r
        else:
            hi = mid
    if best is None:
        r = ok(np.exp(lo))
        if r is None:
            raise RuntimeError("no funnel level passes the impact check")
        best = r
    return best


def through_strikes(branch: Branch, certifier: str, piece_rho, jump_ok=None) -> Certificate:
    """The levels of ``branch``'s pieces: the last one's by ``piece_rho(sys, sol, c, opt, rng,
    stop)`` into the end set, each earlier one's by :func:`hybrid_rho` through its strike into the
    next (``jump_ok`` as there); 0 on the pieces before one whose funnel is empty."""
    sys, vo, sols, rng, stop = branch.system, branch.options, branch.sols, branch.rng, branch.stop
    tried = []

    def piece(sol, c):
        tried.append(c)
        return piece_rho(sys, sol, c, vo, rng, stop)

    rhos = [np.zeros(len(s.t)) for s in sols]
    rhos[-1] = piece(sols[-1], branch.rho_end)
    for i in range(len(sols) - 2, -1, -1):
        if not rhos[i + 1][0] > vo.rho_floor:
            break
        rhos[i] = hybrid_rho(sys, sols[i], sols[i + 1], rhos[i + 1], vo, rng,
                             (vo.rho_floor, 1e3 * float(rhos[i + 1][0])), piece_rho=piece, jump_ok=jump_ok, stop=stop)
    return Certificate(certifier, rhos, stats=Stats(rounds=len(tried)))
