"""The one interface every system implements.

All dynamics functions are vectorised: ``x`` has shape ``(..., n)`` and ``u`` shape ``(..., m)``;
the leading batch dimensions broadcast.  Jacobians are exact (analytic), never finite differences.

A system may be hybrid: it then has a guard function whose zero crossing (from positive to
non-positive, see :attr:`System.guard_direction`) triggers the reset (collision) map.  Fixed-point
systems simply leave ``hybrid = False``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """An axis-aligned box of states; angle coordinates are understood wrapped."""

    low: np.ndarray
    high: np.ndarray

    def sample(self, rng: np.random.Generator, k: int | None = None) -> np.ndarray:
        shape = (len(self.low),) if k is None else (k, len(self.low))
        return rng.uniform(self.low, self.high, size=shape)

    def contains(self, x: np.ndarray) -> np.ndarray:
        return np.all((x >= self.low) & (x <= self.high), axis=-1)


@dataclass(frozen=True)
class Tube(Box):
    """The states within ``margin`` (coordinate by coordinate) of a curve, the polyline through
    ``points`` refined ``refine`` times; ``low``/``high`` is its bounding box, sampled by rejection.
    A walker's region: perturbations of its gait, not the corners of the gait's bounding box."""

    points: np.ndarray | None = None
    margin: np.ndarray | None = None
    refine: int = 8

    def __post_init__(self):
        P = np.asarray(self.points, dtype=float)
        s = np.linspace(0.0, len(P) - 1.0, (len(P) - 1) * self.refine + 1)
        i = np.minimum(s.astype(int), len(P) - 2)
        dense = P[i] + (s - i)[:, None] * (P[i + 1] - P[i])
        object.__setattr__(self, "_dense", dense)

    def contains(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        flat = x.reshape(-1, x.shape[-1])
        near = np.zeros(len(flat), dtype=bool)
        for c in range(0, len(flat), 2048):      # chunks keep the (chunk, points, n) array small
            d = np.abs(flat[c:c + 2048, None, :] - self._dense[None]) <= self.margin
            near[c:c + 2048] = d.all(-1).any(-1)
        return near.reshape(x.shape[:-1]) & super().contains(x)

    def sample(self, rng: np.random.Generator, k: int | None = None) -> np.ndarray:
        if k is None:
            return self.sample(rng, 1)[0]
        out = np.empty((0, len(self.low)))
        while len(out) < k:
            X = rng.uniform(self.low, self.high, size=(3 * (k - len(out)) + 3, len(self.low)))
            out = np.concatenate([out, X[self.contains(X)]])
        return out[:k]


class System:
    """Continuous (possibly hybrid) control-affine-or-not dynamics ``xdot = f(x, u)``."""

    name: str = "system"
    n: int = 0
    m: int = 0
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    #: coordinates that are angles of revolute joints wrapped to [-pi, pi) (periodic in them)
    wrap_mask: np.ndarray = np.zeros(0, dtype=bool)
    u_min: np.ndarray = np.zeros(0)
    u_max: np.ndarray = np.zeros(0)
    Q: np.ndarray = np.zeros((0, 0))
    R: np.ndarray = np.zeros((0, 0))
    #: region that the tree samples from, and region that ``evaluate`` draws initial states from
    sample_region: Box
    eval_region: Box
    #: fixed-point goal (None for a limit-cycle goal)
    x_goal: np.ndarray | None = None
    u_goal: np.ndarray | None = None
    hybrid: bool = False
    #: controller sample time and integration step of rollouts [s]
    control_dt: float = 0.002
    #: shortest rollout of ``evaluate`` [s], and how long the goal must hold the state at its end
    eval_horizon_s: float = 10.0
    settle_s: float = 1.0
    #: guard crossings count when guard(x) goes from > 0 to <= 0 (direction -1)
    guard_direction: int = -1

    # ---- continuous dynamics -------------------------------------------------------------
    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State derivative, shape (..., n)."""
        raise NotImplementedError

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact ``(df/dx, df/du)`` with shapes (..., n, n) and (..., n, m)."""
        raise NotImplementedError

    # ---- hybrid parts (only for hybrid systems) -------------------------------------------
    def guard(self, x: np.ndarray) -> np.ndarray:
        """Scalar guard function, shape (...,); an impact when it crosses zero downwards."""
        raise NotImplementedError

    def guard_gradient(self, x: np.ndarray) -> np.ndarray:
        """d guard / dx, shape (..., n)."""
        raise NotImplementedError

    def guard_active(self, x: np.ndarray) -> np.ndarray:
        """Whether a zero of the guard at x is a real impact (e.g. not the mid-stance scuff)."""
        return np.ones(np.shape(x)[:-1], dtype=bool)

    #: a vector a with guard_active(x) <=> a'x > 0 where that side is a half-space (a walker's
    #: swing leg in front), so that planners can ask for real strikes; None: not linear
    guard_active_normal: np.ndarray | None = None

    def reset(self, x: np.ndarray) -> np.ndarray:
        """Collision map x+ = CD(x-), shape (..., n)."""
        raise NotImplementedError

    def reset_jacobian(self, x: np.ndarray) -> np.ndarray:
        """dCD/dx, shape (..., n, n)."""
        raise NotImplementedError

    def fallen(self, x: np.ndarray) -> np.ndarray:
        """True where the state is a fall (cannot recover); shape (...,)."""
        return np.zeros(np.shape(x)[:-1], dtype=bool)

    def admissible(self, x: np.ndarray) -> np.ndarray:
        """False where a state cannot physically occur (a walker's swing foot below the ground in
        front of it); regions are sampled and funnels probed only at admissible states."""
        return np.ones(np.shape(x)[:-1], dtype=bool)

    def sample_states(self, region: Box, rng: np.random.Generator, k: int | None = None) -> np.ndarray:
        """Uniform samples of the admissible part of ``region`` (rejection)."""
        if k is None:
            return self.sample_states(region, rng, 1)[0]
        out = np.empty((0, len(region.low)))
        while len(out) < k:
            X = region.sample(rng, max(k - len(out), 1))
            out = np.concatenate([out, X[self.admissible(X)]])
        return out[:k]

    #: a state that the demo (`make demo`) simulates from
    demo_x0: tuple[float, ...] = ()
    #: (i, j) coordinate pairs of the phase-plane figures
    phase_planes: tuple[tuple[int, int], ...] = ((0, 1),)

    def draw(self, ax, x: np.ndarray) -> None:
        """Draw the system in state x on a matplotlib axis (animations)."""
        raise NotImplementedError(f"{self.name} has no drawing")

    #: which funnel the policy follows from a state that no funnel holds: "nearest" (least V/rho
    #: of all) or "simulation" (the first of the nearest candidates whose rollout on the model
    #: enters the goal, :mod:`lqrtree.policy.entry`, with ``entry_defaults`` as its EntryOptions;
    #: else the nearest)
    outside_fallback: str = "nearest"
    entry_defaults: dict = {}

    #: documented planning defaults, read by :func:`lqrtree.planner.build_options` (plain data:
    #: the model imports nothing of the planners)
    default_verifier: str = "sampling"
    #: "riccati" (the paper's) or "fitted" (limit cycles: :class:`lqrtree.planner.options.Funnels`)
    default_funnels: str = "riccati"
    collocation_defaults: dict = {}
    verifier_defaults: dict = {}
    #: BuildOptions fields of the system's own (e.g. ``skip_recovered``)
    build_defaults: dict = {}

    # ---- helpers shared by every system ------------------------------------------------------
    def wrap(self, dx: np.ndarray) -> np.ndarray:
        """Wrap the periodic (angle) coordinates of a state difference to [-pi, pi)."""
        idx = np.flatnonzero(self.wrap_mask)
        if len(idx) == 0:
            return dx
        dx = np.array(dx, dtype=float, copy=True)
        for k in idx:            # column by column: boolean-mask indexing is several times slower
            col = dx[..., k]
            col -= 2 * np.pi * np.floor((col + np.pi) / (2 * np.pi))
        return dx

    def saturate(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.u_min, self.u_max)

    # ---- parameters (tree files store them) ---------------------------------------------------
    #: the constructor arguments, each stored under the same attribute name
    param_names: tuple[str, ...] = ()

    def params(self) -> dict:
        """JSON-able constructor arguments that rebuild this model (:meth:`from_params`).  A tree
        file stores them: a loaded tree must run on the model its funnels were verified on, not
        on the registry's defaults."""
        return {k: _param_json(getattr(self, k)) for k in self.param_names}

    @classmethod
    def from_params(cls, params: dict) -> "System":
        """The model of ``params`` (as :meth:`params` writes them, or plain Python values); a
        one-line ValueError for unknown names or bad values."""
        if not isinstance(params, dict):
            raise ValueError(f"{cls.name} parameters must be a mapping, got {type(params).__name__}")
        unknown = sorted(set(params) - set(cls.param_names))
        if unknown:
            raise ValueError(f"unknown {cls.name} parameter(s) {', '.join(map(str, unknown))} "
                             f"(known: {', '.join(cls.param_names)})")
        try:
            return cls(**{k: _param_value(k, v) for k, v in params.items()})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bad {cls.name} parameters: {exc}") from None

    def _check(self, **positive: float) -> None:
        """Reject a model no tree can be built for (one-line ValueError): non-positive physical
        constants, non-finite or wrongly shaped limits, weights and regions."""
        for k, v in positive.items():
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")
        n, m = self.n, self.m
        if self.u_min.shape != (m,) or not np.all(np.isfinite(self.u_min) & (self.u_min < self.u_max)):
            raise ValueError("the input limits must be finite with u_min < u_max")
        Q, R = np.asarray(self.Q, float), np.asarray(self.R, float)
        if Q.shape != (n, n) or not np.all(np.isfinite(Q)) or np.linalg.eigvalsh(0.5 * (Q + Q.T)).min() < 0:
            raise ValueError(f"Q must be a finite positive semidefinite {n}x{n} matrix")
        if R.shape != (m, m) or not np.all(np.isfinite(R)) or np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0:
            raise ValueError(f"R must be a finite positive definite {m}x{m} matrix")
        for name in ("sample_region", "eval_region"):
            r = getattr(self, name)
            if not isinstance(r, Box) or np.shape(r.low) != (n,) or np.shape(r.high) != (n,) \
                    or not np.all(np.isfinite(r.low) & np.isfinite(r.high) & (r.low <= r.high)):
                raise ValueError(f"{name} must be a finite box of {n} states with low <= high")

    def describe(self) -> dict:
        """JSON-able description of the system and its documented defaults."""
        return {
            "name": self.name,
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "Q": np.asarray(self.Q).tolist(),
            "R": np.asarray(self.R).tolist(),
            "sample_region": _region_json(self.sample_region),
            "eval_region": _region_json(self.eval_region),
            "hybrid": self.hybrid,
        }


def _region_json(region: Box):
    """[low, high] of a box; a tube adds its curve and margin."""
    out = [region.low.tolist(), region.high.tolist()]
    if isinstance(region, Tube):
        out.append({"tube_points": np.asarray(region.points).tolist(),
                    "tube_margin": np.asarray(region.margin).tolist(), "refine": region.refine})
    return out


def region_params(region: Box) -> dict:
    """A region as JSON: a box's corners; a tube adds its curve, margin and refinement."""
    out = {"low": np.asarray(region.low, float).tolist(), "high": np.asarray(region.high, float).tolist()}
    if isinstance(region, Tube):
        out.update(points=np.asarray(region.points, float).tolist(),
                   margin=np.asarray(region.margin, float).tolist(), refine=int(region.refine))
    return out


def region_from_params(d: dict) -> Box:
    """The inverse of :func:`region_params` (ValueError for anything else)."""
    keys = set(d)
    if keys == {"low", "high"}:
        return Box(np.asarray(d["low"], float), np.asarray(d["high"], float))
    if keys == {"low", "high", "points", "margin", "refine"}:
        P, M = np.asarray(d["points"], float), np.asarray(d["margin"], float)
        if P.ndim != 2 or len(P) < 2 or M.shape != P.shape[1:] or int(d["refine"]) < 1:
            raise ValueError("a tube needs at least two points, a margin per state and refine >= 1")
        return Tube(np.asarray(d["low"], float), np.asarray(d["high"], float), points=P, margin=M,
                    refine=int(d["refine"]))
    raise ValueError(f"a region has keys low, high (and points, margin, refine for a tube), got {sorted(keys)}")


def _param_json(v):
    if isinstance(v, Box):
        return region_params(v)
    if isinstance(v, np.ndarray):
        return v.astype(float).tolist()
    return float(v)


def _param_value(name: str, v):
    """A stored parameter back as the constructor takes it: regions as boxes, matrices as arrays,
    numbers as finite floats."""
    if isinstance(v, Box):
        return v
    if isinstance(v, dict):
        return region_from_params(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} is not finite")
        return a
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {v!r}")
    if not np.isfinite(v):
        raise ValueError(f"{name} is not finite")
    return float(v)
