"""The ``simulation`` verifier, Reist & Tedrake (2010): start with a large funnel, simulate the closed
loop from states drawn inside it, and shrink it to exclude every rollout that misses the end set."""
from __future__ import annotations

import numpy as np

from ..control import GridSolution
from ..integrate import rk4_step
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .certificate import Branch, Certificate
from .geometry import ellipsoid_samples
from .hybrid import through_strikes
from .options import VerifierOptions


def _rollout_branch(sys: System, sol: GridSolution, X: np.ndarray, k0: np.ndarray) -> np.ndarray:
    """Closed-loop RK4 rollouts along one segment's grid from grid index k0 (per state) to the end.
    Returns the states at every grid index (B, G, n); entries before k0 are NaN."""
    B, n = X.shape
    G = len(sol.t)
    out = np.full((B, G, n), np.nan)
    out[np.arange(B), k0] = X
    x = X.copy()
    h = sol.t[1] - sol.t[0]
    for k in range(int(k0.min()), G - 1):
        active = k0 <= k
        xa = x[active]

        def fcl(xx, a):
            # gains interpolated linearly across the step (a in [0, 1])
            x0 = (1 - a) * sol.x0[k] + a * sol.x0[k + 1]
            u0 = (1 - a) * sol.u0[k] + a * sol.u0[k + 1]
            Kk = (1 - a) * sol.K[k] + a * sol.K[k + 1]
            u = sys.saturate(u0 - sys.wrap(xx - x0) @ Kk.T)
            return sys.f(xx, u)

        x[active] = rk4_step(fcl, xa, h)
        out[active, k + 1] = x[active]
    return out


def simulation_rho(sys: System, sol: GridSolution, rho_final: float, opt: VerifierOptions,
                   rng: np.random.Generator, stop: StopCondition = NEVER) -> np.ndarray:
    """Reist & Tedrake: shrink a large funnel until a whole round of rollouts from inside it ends
    inside the end set.  Raises :class:`lqrtree.stopping.Stopped` between rounds once ``stop``
    holds."""
    G = len(sol.t)
    rho = np.full(G, opt.sim_rho_init)
    rho[-1] = rho_final
    for _ in range(opt.sim_rounds):
        stop.check()
        k0 = rng.integers(0, G - 1, size=opt.sim_samples)
        X = np.empty((opt.sim_samples, sys.n))
        for i, k in enumerate(k0):
            X[i] = sol.x0[k] + ellipsoid_samples(sol.S[k], rho[k], 1, rng)[0]
        paths = _rollout_branch(sys, sol, X, k0)
        d = sys.wrap(paths - sol.x0[None])
        V = np.einsum("bgi,gij,bgj->bg", d, sol.S, d)
        ok = np.isfinite(V[:, -1]) & (V[:, -1] <= rho_final)
        if ok.all():
            return rho
        bad = V[~ok]
        # exclude every state of a failed rollout that lay inside the funnel
        inside = np.where(np.isfinite(bad) & (bad <= rho[None]), bad, np.inf)
        rho = np.minimum(rho, opt.shrink * inside.min(axis=0))
        rho[-1] = rho_final
    return rho


def simulation_goal_rho(sys: System, x0: np.ndarray, u0: np.ndarray, S: np.ndarray, K: np.ndarray,
                        opt: VerifierOptions, rng: np.random.Generator, dt: float = 0.01) -> float:
    """Largest level such that every rollout started inside converges (falsification)."""
    rho = opt.goal_rho_max
    # long enough for the slowest mode of the linear loop to bring V down by e^-16, so that the
    # convergence test below is about the nonlinear loop, not the horizon (the cart-pole's slowest
    # pair, -0.53 s^-1, leaves V at 0.5 % of its start after 5 s: every state "failed")
    A, B = sys.jacobians(x0, u0)
    slow = float(np.max(np.linalg.eigvals(A - B @ K).real))
    horizon = opt.goal_horizon_s if slow >= 0 else max(opt.goal_horizon_s, 8.0 / -slow)
    steps = int(horizon / dt)

    def fcl(xx, s):
        return sys.f(xx, sys.saturate(u0 - sys.wrap(xx - x0) @ K.T))

    for _ in range(opt.sim_rounds):
        X = x0 + ellipsoid_samples(S, rho, opt.sim_samples, rng)
        V0 = np.einsum("bi,ij,bj->b", X - x0, S, X - x0)
        x = X.copy()
        for _ in range(steps):
            x = rk4_step(fcl, x, dt)
        d = sys.wrap(x - x0)
        Vf = np.einsum("bi,ij,bj->b", d, S, d)
        # converged: ended well inside, at a small fraction of where it started
        ok = np.isfinite(Vf) & (Vf <= 1e-3 * np.maximum(V0, 1e-9) + 1e-6)
        if ok.all():
            return float(rho)
        rho = opt.shrink * float(V0[~ok].min())
    return float(rho)


def end_set_hits(sys: System, sol: GridSolution, rho: np.ndarray, rho_final: float, k: int,
                 rng: np.random.Generator) -> np.ndarray:
    """Soundness probe of one branch's funnel: k states drawn uniformly inside it at uniformly
    random grid times (where rho > 0), simulated without noise along the branch; True where the
    rollout ends in the end set {V <= rho_final}."""
    G = len(sol.t)
    valid = np.nonzero(rho[:G - 1] > 0)[0]
    if len(valid) == 0:
        return np.zeros(0, dtype=bool)
    k0 = valid[rng.integers(0, len(valid), size=k)]
    X = np.stack([sol.x0[j] + ellipsoid_samples(sol.S[j], rho[j], 1, rng)[0] for j in k0])
    end = _rollout_branch(sys, sol, X, k0)[:, -1]
    d = sys.wrap(end - sol.x0[-1])
    return np.einsum("bi,ij,bj->b", d, sol.S[-1], d) <= rho_final * (1 + 1e-6)


def simulation_certificate(branch: Branch) -> Certificate:
    """The ``simulation`` certifier's levels: :func:`simulation_rho` on each piece, through a strike
    by the rollouts through the real strike (:func:`lqrtree.funnels.hybrid.through_strikes`)."""
    return through_strikes(branch, "simulation", simulation_rho)


def falsified_later(branch: Branch) -> Certificate:
    """Reist & Tedrake's falsification by the tree: the large level ``sim_rho_init`` ending in the
    end set, falsified later by the samples it holds, run under the whole tree."""
    rhos = [np.full(len(s.t), branch.options.sim_rho_init) for s in branch.sols]
    rhos[-1][-1] = branch.rho_end
    return Certificate("simulation by the tree", rhos)
