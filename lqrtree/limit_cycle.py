"""The goal of a walker: its hybrid limit cycle, the periodic Riccati around it, and its funnel.

* :func:`find_limit_cycle` — periodic hybrid direct collocation (the paper's §IV-C): one step of
  the walker, x_1 = CD(x_N) with x_N on the guard, cost ∫uᵀRu dt, the step length fixed by an option
  (and optionally the speed, which fixes the period).
* :func:`periodic_tvlqr` — the paper's Alg. 1: Riccati backwards over one step, the jump at the
  impact, repeated until S at the end of the step stops changing.
* :func:`cycle_funnel` — the *core*: the largest level whose funnel the closed loop maps into
  itself over one period, the impact included (sampled return map, on the noise-shaped form of
  :func:`cycle_shape`).
* :func:`cycle_basin` — the *basin*: the goal funnel the tree grows from, a larger set on a
  region-scaled form (:func:`basin_shape`) whose sampled states walk into the core within a few
  steps without falling.  The core is where success is judged; the basin is what branches end in.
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
    #: the hip torque has no jump at heel strike (u at the end of the step = u at its start): a
    #: sampled controller holds its input through the impact, and a jump there leaves an O(dt)
    #: error after every step (measured: V after one step of the nominal 4e-3 at 1 kHz)
    continuous_torque: bool = True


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
        if opts.continuous_torque:
            u_first, u_last = z[lay.u_idx[0][0]], z[lay.u_idx[0][-1]]
            for a, b in zip(u_first, u_last):
                prog.AddLinearEqualityConstraint(np.array([[1.0, -1.0]]), [0.0], [a, b])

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


def cycle_tree(sys: System, sol: GridSolution, rho: np.ndarray, meta: dict | None = None,
               core: tuple[np.ndarray, float] | None = None):
    """A tree holding only the goal cycle: one piece that hands over to itself through the impact.
    ``core`` = (S on the piece's grid, level): the invariant set success is judged by (default:
    the piece's own funnel)."""
    from .tree import Piece, Tree
    return Tree(sys, [Piece(sol, np.asarray(rho, float), 0, next_piece=0, next_index=0, impact=True)],
                dict(meta or {}), core=core)


def cycle_shape(sys: System, sol: GridSolution, jump: str = "saltation", decay: float = 0.4,
                sigma: float = 0.05, angle_diffusion: float = 1e-5, max_iter: int = 200,
                timing_sigma: float | None = None) -> GridSolution:
    """The quadratic form of the cycle's funnel: S_V(t) = Sigma(t)^-1, Sigma the periodic covariance
    of the linearised closed loop (TVLQR gains, the jump at the impact) driven by SPEC's velocity
    noise ``sigma`` (plus a little ``angle_diffusion`` so that Sigma is never singular), with the
    deviations weighted by exp(decay * t) so that V decreases at ``decay`` along the linear flow.

    Why not the cost-to-go S: around this gait S is conditioned 4e9 (the stance angle is nearly
    uncontrollable through the hip), so {V <= rho} is a needle that no level certifies; Sigma is
    the shape that noise actually explores, conditioned ~1e5.  The gains stay the TVLQR's."""
    t = sol.t
    G, n = len(t), sys.n
    h = t[1] - t[0]
    A, B = sys.jacobians(sol.x0, sol.u0)
    Acl = A - B @ sol.K + 0.5 * decay * np.eye(n)
    J = jump_matrix(sys, sol.x0[-1], sol.u0[-1], jump, u_plus=sol.u0[0])
    W = np.diag([angle_diffusion] * (n // 2) + [sigma ** 2] * (n - n // 2))
    # a sampled controller knows the strike time only to within a sample: the post-impact state
    # is off the nominal along the flow by that much (and without this term the resync jump would
    # leave Sigma(0+) singular: every post-impact state lies on the guard)
    ts = sys.control_dt if timing_sigma is None else timing_sigma
    Wt = ts ** 2 * np.outer(sol.xd0[0], sol.xd0[0]) + 1e-9 * np.eye(n)

    def rhs(P, M):
        return M @ P + P @ M.T + W

    P0 = np.eye(n) * 1e-3
    for _ in range(max_iter):
        P = P0.copy()
        out = [P]
        for k in range(G - 1):
            M0, M1 = Acl[k], Acl[k + 1]
            Mm = 0.5 * (M0 + M1)
            k1 = rhs(P, M0); k2 = rhs(P + 0.5 * h * k1, Mm)
            k3 = rhs(P + 0.5 * h * k2, Mm); k4 = rhs(P + h * k3, M1)
            P = P + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(P)
        new = J @ P @ J.T + Wt
        change = np.linalg.norm(new - P0) / np.linalg.norm(P0)
        P0 = new
        if change < 1e-10:
            break
    else:
        raise RuntimeError("the cycle's covariance did not converge (closed loop not stable at this decay)")
    Sig = np.array(out)
    Sig = 0.5 * (Sig + np.swapaxes(Sig, 1, 2))
    S = np.linalg.inv(Sig)
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    Sig_dot = Acl @ Sig + Sig @ np.swapaxes(Acl, 1, 2) + W - decay * Sig
    return GridSolution(sol.t, sol.x0, sol.u0, sol.xd0, S, -S @ Sig_dot @ S, sol.K)


def return_map_ok(sys: System, sol: GridSolution, c: float, opts, rng: np.random.Generator,
                  stride: int = 3, per_start: int = 24,
                  after_fraction: float = 0.5) -> tuple[bool, dict]:
    """Does the closed loop map the cycle funnel {V <= c} into itself through the next impact?

    States on the boundary and inside the funnel at every ``stride``-th grid time are run, under
    the tree policy's own impact handling (impact seen from the state stream, clock re-synchronised),
    until a short while after their next heel strike; each must strike once, not fall, and be
    inside the funnel at its clock then.  A sampled certificate of the return map, not a proof."""
    from .funnel import boundary_points, ellipsoid_samples, unit_directions
    from .policy import BatchPolicy
    from .simulation import simulate
    G = len(sol.t)
    T = sol.t[-1] - sol.t[0]
    starts = np.arange(0, G - 1, stride)
    X, k0 = [], []
    for k in starts:
        nb = per_start * 2 // 3
        pts = np.concatenate([boundary_points(sol.S[k], c, unit_directions(sys.n, nb, rng)[2 * sys.n:]),
                              ellipsoid_samples(sol.S[k], c, per_start - nb + 2 * sys.n, rng)])
        X.append(sol.x0[k] + pts)
        k0.append(np.full(len(pts), k))
    X, k0 = np.concatenate(X), np.concatenate(k0)
    keep = sys.admissible(X)
    X, k0 = X[keep], k0[keep]
    tree = cycle_tree(sys, sol, np.full(G, c))
    pol = BatchPolicy(tree, relookup=False)
    pol.reset(len(X))
    pol.start_at(k0)
    dt = sys.control_dt
    after = after_fraction * T
    duration = 1.2 * T + after
    roll = simulate(sys, pol, X, duration, dt)
    first = np.array([ts[0] if ts else np.inf for ts in roll.impact_times])
    struck = np.isfinite(first) & (first + after <= roll.t[-1])
    e = np.where(struck, np.round((np.where(struck, first, 0) + after) / dt).astype(int), 0)
    e = np.minimum(e, len(roll.t) - 1)
    xe = roll.x[np.arange(len(X)), e]
    tau = roll.t[e] - first              # the clock the policy re-synchronised at the strike
    g = np.clip(tau / (sol.t[1] - sol.t[0]), 0, G - 2)
    i0 = g.astype(int)
    a = (g - i0)[:, None]
    x0 = (1 - a) * sol.x0[i0] + a * sol.x0[i0 + 1]
    d = sys.wrap(xe - x0)
    V = np.einsum("bi,bij,bj->b", d, sol.S[i0], d)
    # exactly one heel strike before the check (a second one within `after` would be a stumble)
    n_before = np.array([sum(1 for s in ts if s <= roll.t[ee]) for ts, ee in zip(roll.impact_times, e)])
    ok = struck & ~roll.fallen & (n_before == 1) & (V <= c)
    return bool(ok.all()), {"states": int(len(X)), "failed": int((~ok).sum()),
                            "max_V_over_c": float(np.max(np.where(struck, V, np.inf)) / c)}


def cycle_funnel(sys: System, sol: GridSolution, opts, rng: np.random.Generator,
                 levels: tuple[float, ...] = (0.1, 0.05, 0.025, 0.012, 0.006)) -> tuple[np.ndarray, dict]:
    """rho^l of the limit cycle on the funnel shape ``sol.S`` (see :func:`cycle_shape`): the
    largest of ``levels`` whose constant funnel :func:`return_map_ok` certifies on two independent
    draws of states.  A scan, not a bisection: below ~5e-3 the 1 kHz hold's own error after a step
    is no longer small against the level, so passing is not monotone in the level."""
    tried = []
    for c in levels:
        ok, info = return_map_ok(sys, sol, c, opts, rng)
        if ok:
            ok, info = return_map_ok(sys, sol, c, opts, rng)
        tried.append({"level": c, "passed": bool(ok), **info})
        if ok:
            return np.full(len(sol.t), c), {"level": c, "verifier": "return-map sampling",
                                             "method": "largest passing level of a scan", "tried": tried}
    raise RuntimeError(f"the cycle's funnel fails its return-map check at every level down to {levels[-1]:g}")


def return_map(sys: System, sol: GridSolution, X: np.ndarray, rtol: float = 1e-11) -> np.ndarray:
    """The cycle's return map for the continuous closed loop: from post-impact states X (the clock
    at 0) under the TVLQR about the Hermite nominal (extended along its end velocity, as the
    policy does for a late strike) to the next heel strike, through the reset."""
    from scipy.integrate import solve_ivp
    from scipy.interpolate import CubicHermiteSpline, interp1d
    t = sol.t - sol.t[0]
    T = t[-1]
    nominal = CubicHermiteSpline(t, sol.x0, sol.xd0, axis=0)
    u0_at = interp1d(t, sol.u0, axis=0)          # piecewise linear, as the policy's inputs and gains
    K_at = interp1d(t, sol.K, axis=0)

    def rhs(tau, x):
        if tau <= T:
            x0, u0, K = nominal(tau), u0_at(tau), K_at(tau)
        else:
            x0, u0, K = sol.x0[-1] + (tau - T) * sol.xd0[-1], sol.u0[-1], sol.K[-1]
        u = sys.saturate(u0 - K @ (x - x0))
        return sys.f(x, u)

    def strike(tau, x):
        return sys.guard(x) if (tau > 0.5 * T and sys.guard_active(x)) else 1.0
    strike.terminal, strike.direction = True, -1
    out = np.empty_like(np.atleast_2d(X), dtype=float)
    for i, x in enumerate(np.atleast_2d(X)):
        r = solve_ivp(rhs, (0.0, 1.5 * T), x, events=strike, rtol=rtol, atol=rtol, method="DOP853")
        if not r.t_events[0].size:
            raise RuntimeError("no heel strike within 1.5 periods of the return map's start")
        out[i] = sys.reset(r.y_events[0][0])
    return out


def return_map_taylor(sys: System, sol: GridSolution, eps: float = 1e-4):
    """(P(x0+), J, H): the return map (:func:`return_map`) at the cycle's post-impact state, its
    Jacobian and second derivatives, by central differences (one batch of 1 + 2n + 4 n^2 runs)."""
    n = sys.n
    x = sol.x0[0]
    E = eps * np.eye(n)
    pts = [x] + [x + s * E[j] for j in range(n) for s in (1, -1)]
    pts += [x + a * E[j] + b * E[k] for j in range(n) for k in range(n) for a in (1, -1) for b in (1, -1)]
    Y = return_map(sys, sol, np.array(pts))
    P0 = Y[0]
    J = np.stack([(Y[1 + 2 * j] - Y[2 + 2 * j]) / (2 * eps) for j in range(n)], axis=1)
    H = np.empty((n, n, n))
    base = 1 + 2 * n
    for j in range(n):
        for k in range(n):
            q = Y[base + 4 * (j * n + k): base + 4 * (j * n + k) + 4]      # (+,+), (+,-), (-,+), (-,-)
            H[:, j, k] = (q[0] - q[1] - q[2] + q[3]) / (4 * eps * eps)
    return P0, J, 0.5 * (H + np.swapaxes(H, 1, 2))


def basin_shape(sys: System, sol: GridSolution) -> GridSolution:
    """The basin's quadratic form: the same at every phase, each coordinate scaled by the
    sampling region's margin around the gait (``sys.REGION_MARGIN``), so that level c holds the
    states within sqrt(c) margins of the gait.  Measured on the gait (seed 5, 400 probe states per
    scale): at level 0.0025, where 1280 states of the set all reached the core, this form holds
    39 % of the states within 0.05 margins of the gait; :func:`cycle_shape`'s noise-shaped form
    holds 0 % of them at level 0.0125 and 5 % at 0.8 (130 times its core level): it is a needle
    in the directions that the hip torque cannot reach in one step."""
    G, n = len(sol.t), sys.n
    margin = np.asarray(getattr(sys, "REGION_MARGIN", np.ones(n)), float)
    S = np.broadcast_to(np.diag(1.0 / margin ** 2), (G, n, n)).copy()
    return GridSolution(sol.t, sol.x0, sol.u0, sol.xd0, S, np.zeros_like(S), sol.K)


def basin_trials(sys: System, basin: GridSolution, levels: np.ndarray, core: tuple[np.ndarray, float],
                 rng: np.random.Generator, periods: int = 10, stride: int = 6, per_start: int = 24,
                 uniform_levels: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States of {V_basin <= levels[k]} at every ``stride``-th grid time k (2/3 on the boundary,
    1/3 inside; or, with ``uniform_levels``, each on the boundary of a level drawn uniformly in
    (0, levels[k]]) run under the cycle's controller for ``periods`` periods.  Returns (start grid
    index, V at the start, success): no fall, and inside the core at the end of a period after
    the first, with a strike in that period."""
    from .funnel import boundary_points, ellipsoid_samples, unit_directions
    from .policy import BatchPolicy
    from .simulation import run_periods
    G, n = len(basin.t), sys.n
    T = basin.t[-1] - basin.t[0]
    X, k0 = [], []
    for k in range(0, G - 1, stride):
        c = levels[k]
        if uniform_levels:
            lv = c * rng.uniform(0.0, 1.0, per_start)
            dirs = unit_directions(n, per_start, rng)[2 * n:]
            pts = np.sqrt(lv)[:, None] * boundary_points(basin.S[k], 1.0, dirs)
        else:
            nb = per_start * 2 // 3
            pts = np.concatenate([boundary_points(basin.S[k], c, unit_directions(n, nb, rng)[2 * n:]),
                                  ellipsoid_samples(basin.S[k], c, per_start - nb, rng)])
        X.append(basin.x0[k] + pts)
        k0.append(np.full(len(pts), k))
    X, k0 = np.concatenate(X), np.concatenate(k0)
    keep = sys.admissible(X)
    X, k0 = X[keep], k0[keep]
    # one tree runs the loops (its basin funnel) and judges them (its core)
    judge = cycle_tree(sys, basin, levels, core=core)
    pol = BatchPolicy(judge, relookup=False)
    pol.reset(len(X))
    pol.start_at(k0)
    d = sys.wrap(X - basin.x0[k0])
    V0 = np.einsum("bi,bij,bj->b", d, basin.S[k0], d)
    # period by period; a state that has struck and is inside the core at the end of a period is
    # done (the core maps into itself: :func:`cycle_funnel`), one that fell has failed
    ok = run_periods(sys, pol, X, T, periods, lambda roll, j: cycle_success(judge, roll, min_steps=1) if j > 0
                     else np.zeros(len(roll.x), dtype=bool))
    return k0, V0, ok


def cycle_basin(sys: System, basin: GridSolution, core: tuple[np.ndarray, float],
                rng: np.random.Generator, c_max: float = 0.02, periods: int = 10, stride: int = 6,
                max_rounds: int = 16, shrink: float = 0.8) -> tuple[np.ndarray, dict]:
    """The basin's level rho(t), phase by phase: one round of states at levels spread over
    (0, c_max] at every ``stride``-th grid time, each such time's level set just below its
    smallest failing state, then rounds on the boundary and inside until two in a row have no
    failure (a failure lowers its phase's level below it).  Between the tested times rho is the
    smaller of its two neighbours'.  Falsification by rollouts (Reist & Tedrake's idea, for the
    goal), not a proof: ``lqrtree evaluate`` measures what it buys.  Phase by phase because the
    walker's margin differs along the step: right after the strike a stance-rate deficit of 4 %
    of the region's margin stalls it over the stance foot."""
    G = len(basin.t)
    tested = np.arange(0, G - 1, stride)
    level = np.full(G, c_max)

    def lower(k0, V0, ok):
        for k in np.unique(k0[~ok]):
            level[k] = min(level[k], shrink * float(V0[(k0 == k) & ~ok].min()))

    def spread(lv):
        """rho on the whole grid: each tested time's level, the smaller neighbour's in between."""
        vals = lv[tested]
        nxt = np.append(vals[1:], vals[0])          # the step is periodic
        idx = np.minimum(np.arange(G) // stride, len(tested) - 1)
        out = np.minimum(vals[idx], nxt[idx])
        out[tested] = vals
        return out

    k0, V0, ok = basin_trials(sys, basin, spread(level), core, rng, periods, stride, uniform_levels=True)
    lower(k0, V0, ok)
    rounds = [{"states": int(len(ok)), "failed": int((~ok).sum()), "spread": True}]
    clean = 0
    while clean < 2 and len(rounds) < max_rounds:
        k0, V0, ok = basin_trials(sys, basin, spread(level), core, rng, periods, stride)
        rounds.append({"states": int(len(ok)), "failed": int((~ok).sum())})
        if ok.all():
            clean += 1
        else:
            clean = 0
            lower(k0, V0, ok)
    rho = spread(level)
    if clean < 2:
        raise RuntimeError(f"the cycle's basin did not settle in {max_rounds} rounds "
                           f"(levels {rho.min():.3g} to {rho.max():.3g}; {rounds})")
    return rho, {"level": float(rho.min()), "level_max": float(rho.max()), "verifier": "rollouts into the core",
                 "periods": periods, "shape": "region margins", "rounds": rounds}


@dataclass
class GoalCycle:
    """The goal of a walker's tree: the gait, its basin funnel (``funnel``, ``rho``; what the
    tree grows from), its certified invariant core (``core`` = (S, level); where success is
    judged) and what was measured on the way (``info``)."""

    system: System
    cycle: LimitCycle
    funnel: GridSolution
    rho: np.ndarray
    core: tuple[np.ndarray, float] | None
    info: dict
    #: phase-indexed goals (:func:`transverse_goal`): the transverse basin the rows stand for
    transverse: object = None

    def tree(self):
        t = cycle_tree(self.system, self.funnel, self.rho, {"goal": self.info}, core=self.core)
        t.transverse = self.transverse
        return t


def sos_return_map_level(sys: System, sol: GridSolution, S0: np.ndarray, c_max: float, opts,
                         steps: int = 8) -> tuple[float, dict]:
    """The largest level c <= c_max at which sums of squares certify that the cycle's return map
    (:func:`return_map_taylor`: flow, strike and reset, its degree-2 Taylor polynomial) maps the
    post-impact slice {V_0 <= c} on the guard into itself (:func:`lqrtree.sos.sos_jump_bound`),
    by bisection in log c; 0 when not even c_max / 1000 is certified."""
    from .sos import sos_jump_bound
    taylor = return_map_taylor(sys, sol)
    x = sol.x0[0]

    def ratio(c):
        return sos_jump_bound(sys, x, S0, c, x, S0, opts, taylor=taylor) / c

    tried = [(c_max, ratio(c_max))]
    if tried[-1][1] > 1:
        lo, hi = np.log(c_max * 1e-3), np.log(c_max)
        if ratio(np.exp(lo)) > 1:
            lo = -np.inf
        else:
            for _ in range(steps):
                mid = 0.5 * (lo + hi)
                tried.append((float(np.exp(mid)), ratio(np.exp(mid))))
                lo, hi = (mid, hi) if tried[-1][1] <= 1 else (lo, mid)
        c = float(np.exp(lo))
    else:
        c = float(c_max)
    return c, {"level": c, "verifier": "sos (return map)", "floquet_moduli":
               np.sort(np.abs(np.linalg.eigvals(taylor[1])))[::-1].tolist(),
               "gamma_over_c": [{"level": float(a), "ratio": float(b)} for a, b in tried],
               "method": "the post-impact slice on the guard through the degree-2 Taylor polynomial "
                         "of the continuous closed loop's return map, one SDP per level"}


def goal_cycle(sys: System, gait: GaitOptions | None = None, verifier_options=None, seed: int = 0,
               verifier: str | None = None) -> GoalCycle:
    """Everything the tree needs of its goal: the gait, its controller (Alg. 1), its certified
    core (:func:`cycle_funnel`; with ``verifier="sos"`` also :func:`sos_return_map_level`, the
    core's level the smaller of the two) and its basin (:func:`cycle_basin`)."""
    from .verification import VerifierOptions
    gait = gait or GaitOptions()
    vo = verifier_options or VerifierOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, info = periodic_tvlqr(sys, cycle, gait)
    shaped = cycle_shape(sys, sol, jump="resync")
    rng = np.random.default_rng([seed, 17])
    rho_core, finfo = cycle_funnel(sys, shaped, vo, rng)
    level = float(rho_core[0])
    if verifier == "sos":
        level, sinfo = sos_return_map_level(sys, sol, shaped.S[0], level, vo)
        if not level > 0:
            raise RuntimeError("SoS certifies no level of the cycle's return map")
        finfo = dict(finfo, level=level, sos=sinfo, verifier="return-map sampling and sos (return map)")
    core = (shaped.S, level)
    basin = basin_shape(sys, sol)
    rho, binfo = cycle_basin(sys, basin, core, rng)
    return GoalCycle(sys, cycle, basin, rho, core, {"riccati": info, "funnel": finfo, "basin": binfo,
                                                    **cycle.summary()})


def transverse_goal(sys: System, gait: GaitOptions | None = None, seed: int = 0) -> GoalCycle:
    """The phase-indexed goal (:mod:`lqrtree.funnels.transverse`): the gait, its transverse law and
    certified funnel (the core, where success is judged), the transverse basin certified by
    rollouts into it, and its rows as branches see them (:func:`~lqrtree.funnels.transverse.goal_rows`)."""
    from .funnels.transverse import gait_funnel, goal_rows, transverse_basin
    gait = gait or GaitOptions()
    cycle = find_limit_cycle(sys, gait, seed=seed)
    sol, rinfo = periodic_tvlqr(sys, cycle, gait)
    rng = np.random.default_rng([seed, 17])
    core = gait_funnel(sys, sol, rng)
    basin = transverse_basin(sys, core, rng)
    fr = core.frame
    S, Sdot, K, rho = goal_rows(sys, basin, rng)
    rows = GridSolution(fr.t, fr.x0, fr.u0, fr.xd0, S, Sdot, K)
    info = {"riccati": rinfo, "funnel": core.info, "basin": basin.info, "funnels": "transverse",
            **cycle.summary(), "period_s": fr.period}
    return GoalCycle(sys, cycle, rows, rho, None, info, transverse=basin)


def cycle_success(tree, roll, min_steps: int = 10) -> np.ndarray:
    """SPEC §3 success for a walker: at least ``min_steps`` heel strikes without a fall, and the
    final state inside the limit cycle's invariant funnel (the core, ``tree.core``) at the time of
    the cycle that best fits it (found by a fine scan of V, then Newton steps along the nominal's velocity: the funnel is thin enough
    along the flow that a millisecond off reads as outside)."""
    tv = getattr(tree, "transverse", None)
    if tv is not None:
        # phase-indexed goal: inside its certified funnel at whatever phase the walker has
        return (roll.impacts >= min_steps) & ~roll.fallen & tv.core.contains(tree.system, roll.x[:, -1])
    from .policy import _hermite
    goal = tree.pieces[0]
    sol = goal.sol
    core_S, core_c = tree.core if tree.core is not None else (sol.S, None)
    G = len(sol.t)
    h = sol.t[1] - sol.t[0]
    T = sol.t[-1] - sol.t[0]
    fl = {"x0": sol.x0, "xd0": sol.xd0}

    def nominal(tau):
        """Nominal state, velocity, S and rho at cycle times tau in [0, 1.1 T] (extended past the
        end along the end velocity: a late strike, tracked as the policy does)."""
        g = np.clip(tau / h, 0, G - 1 - 1e-9)
        i0 = g.astype(int)
        a = g - i0
        x0 = _hermite(fl, i0, i0 + 1, a, h)
        late = np.maximum(tau - T, 0.0)
        x0 = x0 + late[:, None] * sol.xd0[-1]
        xd = (1 - a)[:, None] * sol.xd0[i0] + a[:, None] * sol.xd0[i0 + 1]
        near = np.where(a < 0.5, i0, i0 + 1)
        rho = (1 - a) * goal.rho[i0] + a * goal.rho[i0 + 1] if core_c is None else np.full(len(tau), core_c)
        return x0, xd, core_S[near], rho

    x_end = roll.x[:, -1]
    wrap = tree.system.wrap
    # a scan of V itself (the core's form is conditioned ~1e5: the Euclidean nearest time can sit
    # where V is far above its least value), then Newton steps, keeping the smaller V
    grid = np.linspace(0, 1.1 * T, 16 * G)
    xg, _, Sg, rg = nominal(grid)
    V = np.empty(len(x_end))
    tau = np.empty(len(x_end))
    for a in range(0, len(x_end), 64):
        d = wrap(x_end[a:a + 64, None, :] - xg[None])
        Vg = np.einsum("bgi,gij,bgj->bg", d, Sg, d) / rg[None]
        best = np.argmin(Vg, axis=1)
        tau[a:a + 64], V[a:a + 64] = grid[best], Vg[np.arange(len(best)), best]
    t_n = tau.copy()
    for _ in range(3):
        x0, xd, S, rho = nominal(t_n)
        d = wrap(x_end - x0)
        t_n = np.clip(t_n + np.einsum("bi,bij,bj->b", xd, S, d) /
                      np.maximum(np.einsum("bi,bij,bj->b", xd, S, xd), 1e-12), 0, 1.1 * T)
    x0, _, S, rho = nominal(t_n)
    d = wrap(x_end - x0)
    V = np.minimum(V, np.einsum("bi,bij,bj->b", d, S, d) / rho)
    inside = V <= 1.0
    return (roll.impacts >= min_steps) & ~roll.fallen & inside
