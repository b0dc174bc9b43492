"""What a tree grows towards, and how arriving there is judged: one :class:`Goal` type, a fixed
point's here (:class:`FixedPointGoal`), a limit cycle's in :mod:`lqrtree.goal.cycle`.

A goal knows its own pieces of the tree (node 0), its certified sets as tests on states
(:meth:`Goal.holds`: ``"core"``, the set success is judged by; ``"basin"``, the set branches end
in), SPEC §3's success test on a run (:meth:`Goal.success`), how long it takes to keep its promise
(:meth:`Goal.settle_s`) and what a tree file stores of it beyond its pieces.  How a goal is made
and certified is :mod:`lqrtree.goal.certify`.
"""
from __future__ import annotations

import numpy as np

from ..closedloop.chain import Piece
from ..control import GridSolution

#: with noise, a fixed point's success set: the stationary spread of its LQR's linear closed loop
#: under the same noise, {d' Sigma^-1 d <= chi2_n(NOISY_QUANTILE)}, holding the state for at least
#: NOISY_SHARE of the last settle_s seconds (SPEC §3: no certified set holds a state noise moves)
NOISY_QUANTILE = 0.999
NOISY_SHARE = 0.95


class Goal:
    """The interface of a tree's goal (see the module's docstring)."""

    #: "fixed point" or "limit cycle"
    kind: str = ""
    #: what was measured when it was made (JSON-able; a tree file's ``meta["goal"]``)
    info: dict

    def pieces(self) -> list[Piece]:
        """The goal's pieces of a tree (node 0)."""
        raise NotImplementedError

    def holds(self, system, X: np.ndarray, of: str = "core") -> np.ndarray:
        """Whether states X lie in the goal's certified set (``"core"``) or in the set that
        branches end in (``"basin"``)."""
        raise NotImplementedError

    def success(self, system, roll, sigma: float = 0.0) -> np.ndarray:
        """SPEC §3's success per rollout (with noise ``sigma``, its noisy test)."""
        raise NotImplementedError

    def success_test(self, system, sigma: float) -> str:
        """The words of :meth:`success`'s test (reported by ``evaluate``)."""
        raise NotImplementedError

    def settle_s(self, system) -> float:
        """How long after a branch ends the goal keeps its promise [s]."""
        return system.settle_s

    def arrays(self) -> dict:
        """Plain arrays a tree file stores for the goal beyond its pieces."""
        return {}

    def meta(self) -> dict:
        """JSON a tree file stores for the goal beyond ``meta["goal"]``."""
        return {}


class FixedPointGoal(Goal):
    """A fixed point (x, u) under its LQR (S, K) with region of attraction {V <= rho}: one
    stationary piece whose two identical rows hold them."""

    kind = "fixed point"

    def __init__(self, x: np.ndarray, u: np.ndarray, S: np.ndarray, K: np.ndarray, rho: float,
                 info: dict | None = None):
        two = lambda a: np.stack([a, a])
        n = len(x)
        self.sol = GridSolution(np.array([0.0, 1.0]), two(x), two(u), np.zeros((2, n)), two(S),
                                np.zeros((2, n, n)), two(K))
        self.rho = float(rho)
        self.info = dict(info or {})

    @classmethod
    def of_piece(cls, piece: Piece, info: dict | None = None) -> "FixedPointGoal":
        s = piece.sol
        return cls(s.x0[0], s.u0[0], s.S[0], s.K[0], float(piece.rho[0]), info)

    @property
    def x(self) -> np.ndarray:
        return self.sol.x0[0]

    def pieces(self) -> list[Piece]:
        return [Piece(self.sol, np.array([self.rho, self.rho]), 0, next_piece=0, next_index=0, stationary=True)]

    def value(self, system, X: np.ndarray) -> np.ndarray:
        d = system.wrap(np.asarray(X, float) - self.x)
        return np.einsum("...i,ij,...j->...", d, self.sol.S[0], d)

    def holds(self, system, X, of="core"):
        return self.value(system, X) <= self.rho

    def noise_spread(self, system, sigma: float) -> np.ndarray:
        """Sigma^-1 of the LQR's stationary spread under velocity noise ``sigma`` (SPEC §6)."""
        from scipy.linalg import solve_continuous_lyapunov
        A, B = system.jacobians(self.sol.x0[0], self.sol.u0[0])
        n = system.n
        W = np.diag([0.0] * (n - n // 2) + [sigma ** 2] * (n // 2))
        Sig = solve_continuous_lyapunov(A - B @ self.sol.K[0], -W)
        return np.linalg.inv(0.5 * (Sig + Sig.T))

    def success(self, system, roll, sigma=0.0):
        """In the region of attraction during the whole last ``settle_s`` seconds (with noise: in
        the noise's stationary spread for NOISY_SHARE of them)."""
        dt = roll.t[1] - roll.t[0]
        last = max(1, int(round(system.settle_s / dt)))
        d = system.wrap(roll.x[:, -last:] - self.x)
        if sigma > 0:
            from scipy.stats import chi2
            V = np.einsum("bti,ij,btj->bt", d, self.noise_spread(system, sigma), d)
            return (np.mean(V <= chi2.ppf(NOISY_QUANTILE, system.n), axis=1) >= NOISY_SHARE) & ~roll.fallen
        V = np.einsum("bti,ij,btj->bt", d, self.sol.S[0], d)
        return np.all(V <= self.rho, axis=1) & ~roll.fallen

    def success_test(self, system, sigma):
        if sigma <= 0:
            return "goal funnel"
        return (f"noise's stationary spread ({NOISY_QUANTILE:g} quantile, {NOISY_SHARE:g} of the last "
                f"{system.settle_s:g} s)")
