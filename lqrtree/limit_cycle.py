"""The goal of a walker: its hybrid limit cycle, the periodic Riccati around it, and its funnel.

* :func:`find_limit_cycle` — periodic hybrid direct collocation (the paper's §IV-C): one step of
  the walker, x_1 = CD(x_N) with x_N on the guard, cost ∫uᵀRu dt, the step length fixed by an option
  (and optionally the speed, which fixes the period).
* :func:`periodic_tvlqr` — the paper's Alg. 1: Riccati backwards over one step, the jump at the
  impact, repeated until S at the end of the step stops changing.
* :func:`cycle_funnel` — the largest level whose funnel the closed loop maps into itself over one
  period, the impact included.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np

from .control import GridSolution, jump_matrix, tvlqr_segment
from .systems.base import System
from .trajectory import Segment, Trajectory
from .trajopt import CollocationOptions, _autodiff, collocate


@dataclass
class GaitOptions:
    """How the goal gait is chosen (documented defaults)."""

    step_length: float = 0.35              #: m, toe to toe at heel strike
    speed: float | None = 0.4              #: m/s (fixes the period); None: period free
    knots: int = 31
    period_bounds: tuple[float, float] = (0.3, 2.0)
    timeout_s: float = 120.0
    #: |leg angle| bound along the gait [rad] and rate bound [rad/s]: keeps the gait a walk
    max_angle: float = 0.8
    max_rate: float = 12.0
    #: leading fraction of the step with no guard constraint (the legs have not crossed yet, the
    #: swing foot is behind and cannot strike)
    guard_free_fraction: float = 0.3
    riccati_tol: float = 1e-6              #: relative Frobenius change that ends Alg. 1
    riccati_max_iter: int = 200
    jump: str = "saltation"                #: impact linearisation: "saltation" or "reset" (paper)


@dataclass
class LimitCycle:
    trajectory: Trajectory
    period: float
    step_length: float
    speed: float
    cost: float
    info: dict

    def summary(self) -> dict:
        return {"period_s": self.period, "step_length_m": self.step_length, "speed_m_s": self.speed,
                "cost": self.cost, **self.info}


def find_limit_cycle(sys: System, opts: GaitOptions | None = None, seed: int = 0) -> LimitCycle:
    """Periodic collocation of one step; raises RuntimeError if no gait is found."""
    opts = opts or GaitOptions()
    L = opts.step_length
    alpha = math.asin(L / (2 * sys.l))       # half inter-leg angle at heel strike (flat ground)
    b = np.array([opts.max_angle, opts.max_angle, opts.max_rate, opts.max_rate])
    lo = -b.copy()

    co = CollocationOptions(knots=opts.knots, duration_bounds=opts.period_bounds, time_weight=0.0,
                            timeout_s=opts.timeout_s, major_iterations=1000, state_bounds=(lo, b))
    if opts.speed is not None:
        T = L / opts.speed
        co.duration_bounds = (T, T)
    N = opts.knots
    T0 = float(np.mean(co.duration_bounds))
    lam = np.linspace(0, 1, N)
    # a symmetric first guess: the legs trade places at constant rates
    X = np.stack([alpha - 2 * alpha * lam, -alpha + 2 * alpha * lam,
                  np.full(N, -2 * alpha / T0), np.full(N, 2 * alpha / T0)], axis=1)
    U = np.zeros((N, 1))
    t = np.linspace(0, T0, N)
    guess = Trajectory([Segment(t, X, U, sys.f(X, U))])

    def extra(prog, z, lay):
        xN = z[lay.x_idx[0][-1]]

        def step(zv):
            return np.array([sys.step_length(zv)]), sys.step_length_gradient(zv)[None, :]
        prog.AddConstraint(_autodiff(step), [L], [L], xN)
        # no heel strike before the end: the guard stays non-negative at interior knots
        # (the guard of a walker on a plane is linear in the angles: g'x + c)
        g = sys.guard_gradient(np.zeros(sys.n))
        c = float(sys.guard(np.zeros(sys.n)))
        for xi in lay.x_idx[0][1 + int(opts.guard_free_fraction * (len(lay.x_idx[0]) - 2)):-1]:
            prog.AddLinearConstraint(g[None, :], [-c], [np.inf], z[xi])

    res = collocate(sys, None, None, periodic=True, options=co, rng=np.random.default_rng(seed),
                    guess=guess, extra_constraints=extra)
    if not res.success:
        raise RuntimeError(f"no limit cycle found ({res.status})")
    traj = res.trajectory
    seg = traj.segments[0]
    period = seg.tf - seg.t0
    step = float(sys.step_length(seg.x[-1]))
    return LimitCycle(traj, period, step, step / period, traj.cost(sys.R),
                      {"solver": res.solver, "status": res.status, "knots": N})


def periodic_tvlqr(sys: System, cycle: LimitCycle, opts: GaitOptions | None = None,
                   substeps: int = 4) -> tuple[GridSolution, dict]:
    """Alg. 1: iterate the Riccati over one step with the jump until S(t_f) converges."""
    opts = opts or GaitOptions()
    seg = cycle.trajectory.segments[0]
    J = jump_matrix(sys, seg.x[-1], seg.u[-1], opts.jump, u_plus=seg.u[0])
    Sf = np.asarray(sys.Q, float).copy()
    history = []
    for it in range(1, opts.riccati_max_iter + 1):
        sol = tvlqr_segment(sys, seg, Sf, substeps=substeps)
        Sf_new = J.T @ sol.S[0] @ J
        Sf_new = 0.5 * (Sf_new + Sf_new.T)
        change = float(np.linalg.norm(Sf_new - Sf) / max(1.0, np.linalg.norm(Sf)))
        history.append(change)
        Sf = Sf_new
        if change < opts.riccati_tol:
            break
    sol = tvlqr_segment(sys, seg, Sf, substeps=substeps)
    converged = history[-1] < opts.riccati_tol
    return sol, {"iterations": len(history), "converged": converged, "final_change": history[-1],
                 "jump": opts.jump}


def cycle_tree(sys: System, sol: GridSolution, rho: np.ndarray, meta: dict | None = None):
    """A tree holding only the goal cycle: one piece that hands over to itself through the impact."""
    from .tree import Piece, Tree
    return Tree(sys, [Piece(sol, np.asarray(rho, float), 0, next_piece=0, next_index=0, impact=True)],
                dict(meta or {}))


def cycle_funnel(sys: System, sol: GridSolution, opts, rng: np.random.Generator,
                 c_range: tuple[float, float] = (1e-6, 1e2)) -> np.ndarray:
    """rho^l(t) of the limit cycle: the largest level at the end of the step whose funnel (sampling
    conditions over the step) the closed loop maps into itself through the impact."""
    from .verification import hybrid_rho
    return hybrid_rho(sys, sol, sol, None, opts, rng, c_range)


def cycle_success(tree, roll, min_steps: int = 10) -> np.ndarray:
    """SPEC §3 success for a walker: at least ``min_steps`` heel strikes without a fall, and the
    final state inside the limit cycle's funnel (at some time of the cycle)."""
    fl = tree.flat()
    goal_rows = np.nonzero(np.array([tree.pieces[p].node == 0 for p in fl["piece"]]) & (fl["rho"] > 0))[0]
    x_end = roll.x[:, -1]
    d = tree.system.wrap(x_end[:, None, :] - fl["x0"][goal_rows][None])
    V = np.einsum("bki,kij,bkj->bk", d, fl["S"][goal_rows], d)
    inside = np.any(V <= fl["rho"][goal_rows][None], axis=1) if len(goal_rows) else np.zeros(len(x_end), bool)
    return (roll.impacts >= min_steps) & ~roll.fallen & inside
