"""Growing the tree (the paper's Alg. 2): sample, skip if covered, connect to the nearest node by
collocation, stabilise by TVLQR with the parent's funnel as final cost, verify, add; stop after
MAXITER consecutive samples that were covered or failed.

Each extension is a pure function of (tree snapshot, sample, seed) — :func:`extend` — so that a
batch of them can be mapped over worker processes; the results are then added in sample order,
which keeps a build reproducible for a given seed and number of workers.
"""
from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field, asdict

import numpy as np

from . import __version__
from .control import GridSolution, lqr, tvlqr
from .systems import System, get_system
from .trajopt import CollocationOptions, collocate
from .tree import Piece, Tree
from . import verification as ver


#: set by the first Ctrl-C of a build: solves end early and the build stops with its tree
_STOP = threading.Event()


@dataclass
class BuildOptions:
    """Everything a build depends on (stored in the tree's metadata)."""

    verifier: str = "sampling"
    seed: int = 0
    max_iter: int = 500          #: stop after this many consecutive covered-or-failed samples
    max_samples: int = 100_000   #: hard cap on samples drawn
    max_nodes: int = 5_000
    workers: int = 1
    collocation: CollocationOptions = field(default_factory=CollocationOptions)
    verifier_options: ver.VerifierOptions = field(default_factory=ver.VerifierOptions)
    jump: str = "saltation"
    substeps: int = 4
    #: False connects covered samples too (dense trees for benchmarks; not Alg. 2)
    skip_covered: bool = True

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Extension:
    """Result of one attempt to connect a sample to the tree."""

    success: bool
    reason: str
    sols: list[GridSolution] | None = None
    rhos: list[np.ndarray] | None = None
    parent_row: int = -1
    timings: dict = field(default_factory=lambda: {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0})


def verify_branch(sys: System, sol: GridSolution, rho_final: float, opts: BuildOptions,
                  rng: np.random.Generator) -> np.ndarray:
    if opts.verifier == "sampling":
        return ver.sampling_rho(sys, sol, rho_final, opts.verifier_options, rng)
    if opts.verifier == "simulation":
        return ver.simulation_rho(sys, sol, rho_final, opts.verifier_options, rng)
    if opts.verifier == "sos":
        from .sos import sos_rho
        return sos_rho(sys, sol, rho_final, opts.verifier_options, rng)
    raise ValueError(f"unknown verifier {opts.verifier!r}")


def goal_tree(sys: System, opts: BuildOptions, rng: np.random.Generator) -> Tree:
    """A tree holding only the goal: the LQR at the fixed point and its region of attraction."""
    if sys.x_goal is None:
        raise NotImplementedError(f"{sys.name}: trees around a limit cycle are not available yet; "
                                  f"`lqrtree limit-cycle --out DIR` finds the gait and its controller")
    xg, ug = sys.x_goal, sys.u_goal
    K, S = lqr(sys, xg, ug)
    vo = opts.verifier_options
    if opts.verifier == "sampling":
        rho = ver.sampling_goal_rho(sys, xg, ug, S, K, vo, rng)
    elif opts.verifier == "simulation":
        rho = ver.simulation_goal_rho(sys, xg, ug, S, K, vo, rng)
    else:
        from .sos import sos_goal_rho
        rho = sos_goal_rho(sys, xg, ug, S, K, vo)
    two = lambda a: np.stack([a, a])
    sol = GridSolution(np.array([0.0, 1.0]), two(xg), two(ug), np.zeros((2, sys.n)), two(S),
                       np.zeros((2, sys.n, sys.n)), two(K))
    return Tree(sys, [Piece(sol, np.array([rho, rho]), 0, next_piece=0, next_index=0, stationary=True)])


def alternative_starts(sys: System, start: np.ndarray, target: np.ndarray) -> list[np.ndarray]:
    """The start with one wrapped angle shifted by a full turn, the shorter way round first: the
    same physical state, whose straight-line guess to the target goes round the other side."""
    out = []
    for i in np.flatnonzero(sys.wrap_mask):
        first = 1.0 if start[i] <= target[i] else -1.0
        for sign in (first, -first):
            alt = np.array(start, dtype=float, copy=True)
            alt[i] += sign * 2 * np.pi
            out.append(alt)
    return out


def consistent_nominal(sys: System, sols: list[GridSolution], target: np.ndarray, S_end: np.ndarray,
                       rho_end: float) -> tuple[list[GridSolution], float]:
    """The closed-loop rollout (RK4 on the TVLQR grid, saturated TVLQR about the collocation
    solution, gains and nominal linear between grid points) as the nominal, with its TVLQR.

    Its grid states satisfy xdot = f(x, u) exactly, so the verifier sees no drift of the nominal
    from the interpolant's defects.  It ends a little off the connection point: the end level
    shrinks to (sqrt(rho_end) - |x_end - target|_S)^2, whose ellipsoid (same S) lies inside the
    parent's.  One continuous segment only (fixed-point trees)."""
    from .trajectory import Segment, Trajectory
    sol = sols[0]
    G = len(sol.t)
    X = np.empty_like(sol.x0)
    U = np.empty_like(sol.u0)
    X[0] = sol.x0[0]
    x = X[0].copy()
    for k in range(G - 1):
        h = sol.t[k + 1] - sol.t[k]

        def fcl(xx, a):
            x0 = (1 - a) * sol.x0[k] + a * sol.x0[k + 1]
            u0 = (1 - a) * sol.u0[k] + a * sol.u0[k + 1]
            Kk = (1 - a) * sol.K[k] + a * sol.K[k + 1]
            u = sys.saturate(u0 - Kk @ sys.wrap(xx - x0))
            return sys.f(xx, u), u

        k1, U[k] = fcl(x, 0.0)
        k2, _ = fcl(x + 0.5 * h * k1, 0.5)
        k3, _ = fcl(x + 0.5 * h * k2, 0.5)
        k4, _ = fcl(x + h * k3, 1.0)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X[k + 1] = x
    U[-1] = sys.saturate(sol.u0[-1] - sol.K[-1] @ sys.wrap(X[-1] - sol.x0[-1]))
    miss = sys.wrap(X[-1] - target)
    shrunk = max(0.0, np.sqrt(rho_end) - np.sqrt(max(float(miss @ S_end @ miss), 0.0))) ** 2
    seg = Segment(sol.t.copy(), X, U, sys.f(X, U))
    return tvlqr(sys, Trajectory([seg]), S_end, substeps=1), shrunk


def extend(sys: System, x0: np.ndarray, S: np.ndarray, rho: np.ndarray, rows: np.ndarray,
           x_s: np.ndarray, seed, opts: BuildOptions) -> Extension:
    """Try to connect sample ``x_s`` to the tree given by its rows (x0, S, rho) — a snapshot.

    Returns the new branch (TVLQR grid and verified rho) ending at the nearest row, or the
    reason it failed.  Never raises for planning failures.
    """
    rng = np.random.default_rng(seed)
    tm = {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0}
    d = sys.wrap(x_s - x0)
    cost = np.einsum("ki,kij,kj->k", d, S, d)
    j = int(np.argmin(cost))
    target = x0[j]
    start = target + sys.wrap(x_s - target)
    t = time.perf_counter()
    res = collocate(sys, start, target, options=opts.collocation, rng=rng, abort=_STOP.is_set)
    if not res.success and opts.collocation.alternative_windings:
        for alt in alternative_starts(sys, start, target):
            if _STOP.is_set():
                break
            res = collocate(sys, alt, target, options=opts.collocation, rng=rng, abort=_STOP.is_set)
            if res.success:
                break
    tm["trajopt"] = time.perf_counter() - t
    if not res.success:
        return Extension(False, f"collocation failed ({res.status})", timings=tm)
    t = time.perf_counter()
    sols = tvlqr(sys, res.trajectory, S[j], substeps=opts.substeps, jump=opts.jump)
    rho_end = float(rho[j])
    if opts.collocation.closed_loop_nominal:
        # the rollout's end misses the connection point a little; where that would cost more
        # than 3/4 of the end level, the collocation solution itself is verified instead
        cl_sols, cl_rho = consistent_nominal(sys, sols, target, S[j], rho_end)
        if cl_rho >= 0.25 * rho_end:
            sols, rho_end = cl_sols, cl_rho
    tm["tvlqr"] = time.perf_counter() - t
    t = time.perf_counter()
    try:
        r = verify_branch(sys, sols[0], rho_end, opts, rng)
    except Exception as exc:  # a numerically failed program rejects the branch, not the build
        tm["verify"] = time.perf_counter() - t
        return Extension(False, f"verification failed ({type(exc).__name__}: {exc})", timings=tm)
    tm["verify"] = time.perf_counter() - t
    if not r[0] > opts.verifier_options.rho_floor:
        return Extension(False, "verified funnel is empty at the sample", timings=tm)
    return Extension(True, "added", [sols[0]], [r], int(rows[j]), tm)


def _snapshot(tree: Tree):
    fl = tree.flat()
    rows = np.nonzero(fl["rho"] > 0)[0]
    return fl["x0"][rows], fl["S"][rows], fl["rho"][rows], rows


@dataclass
class BuildReport:
    system: str
    verifier: str
    seed: int
    samples: int = 0
    nodes: int = 1
    converged: bool = False
    interrupted: bool = False
    wall_time_s: float = 0.0
    time_breakdown_s: dict = field(default_factory=lambda: {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0, "other": 0.0})
    samples_inside: int = 0
    samples_failed: int = 0
    failure_reasons: dict = field(default_factory=dict)
    version: str = __version__

    def to_json(self) -> dict:
        return asdict(self)


def build(system: System | str, opts: BuildOptions | None = None, *, progress=None,
          checkpoint=None, checkpoint_every_s: float = 30.0) -> tuple[Tree, BuildReport]:
    """Grow a tree (Alg. 2).  ``progress(report)`` is called after each sample;
    ``checkpoint(tree, report)`` now and then and at the end.  Ctrl-C stops cleanly: the partial
    tree and its report are returned with ``interrupted=True``."""
    sys = get_system(system) if isinstance(system, str) else system
    opts = opts or BuildOptions()
    if opts.verifier not in ver.VERIFIERS:
        raise ValueError(f"unknown verifier {opts.verifier!r} (choose from {', '.join(ver.VERIFIERS)})")
    t_start = time.perf_counter()
    rep = BuildReport(sys.name, opts.verifier, opts.seed)
    rng = np.random.default_rng(opts.seed)
    tv = time.perf_counter()
    tree = goal_tree(sys, opts, np.random.default_rng([opts.seed, 2**31]))
    rep.time_breakdown_s["verify"] += time.perf_counter() - tv
    tree.meta = {"build_options": opts.to_json(), "system_description": sys.describe()}
    streak = 0
    if checkpoint is not None:          # the goal alone is already a usable tree
        _finish(rep, t_start)
        tree.meta["build_report"] = rep.to_json()
        checkpoint(tree, rep)
    last_ck = time.perf_counter()
    from .parallel import make_executor
    pool = make_executor(opts.workers)
    _STOP.clear()
    previous = None
    if threading.current_thread() is threading.main_thread():
        def on_sigint(signum, frame):
            if _STOP.is_set():           # a second Ctrl-C: stop right now
                raise KeyboardInterrupt
            _STOP.set()
        previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        while (streak < opts.max_iter and rep.samples < opts.max_samples and tree.n_nodes < opts.max_nodes
               and not _STOP.is_set()):
            batch = []
            while len(batch) < opts.workers and rep.samples < opts.max_samples:
                x_s = sys.sample_region.sample(rng)
                rep.samples += 1
                if opts.skip_covered and tree.contains(x_s):
                    rep.samples_inside += 1
                    streak += 1
                    if streak >= opts.max_iter:
                        break
                    continue
                batch.append((x_s, [opts.seed, rep.samples]))
            if not batch:
                continue
            snap = _snapshot(tree)
            results = pool.map(extend, [(sys, *snap, x_s, sd, opts) for x_s, sd in batch])
            if _STOP.is_set():
                break                    # the batch was cut short: its results do not count
            for (x_s, _), ext in zip(batch, results):
                for k, v in ext.timings.items():
                    rep.time_breakdown_s[k] += v
                # a branch planned against the snapshot is still valid: the tree only grows
                if ext.success and not (opts.skip_covered and tree.contains(x_s)):
                    tree.add_node(ext.sols, ext.rhos, ext.parent_row)
                    streak = 0
                elif ext.success:
                    rep.samples_inside += 1
                    streak += 1
                else:
                    rep.samples_failed += 1
                    key = ext.reason.split(" (")[0]
                    rep.failure_reasons[key] = rep.failure_reasons.get(key, 0) + 1
                    streak += 1
            rep.nodes = tree.n_nodes
            if progress is not None:
                progress(rep, streak, opts.max_iter)
            if checkpoint is not None and time.perf_counter() - last_ck > checkpoint_every_s:
                _finish(rep, t_start)
                tree.meta["build_report"] = rep.to_json()
                checkpoint(tree, rep)
                last_ck = time.perf_counter()
        rep.converged = streak >= opts.max_iter
    except KeyboardInterrupt:
        rep.interrupted = True
    finally:
        pool.close()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    if _STOP.is_set():
        rep.interrupted = True
        rep.converged = False
        _STOP.clear()
    rep.nodes = tree.n_nodes
    _finish(rep, t_start)
    tree.meta["build_report"] = rep.to_json()
    if checkpoint is not None:
        checkpoint(tree, rep)
    return tree, rep


def _finish(rep: BuildReport, t_start: float) -> None:
    rep.wall_time_s = time.perf_counter() - t_start
    tb = rep.time_breakdown_s
    tb["other"] = max(0.0, rep.wall_time_s - tb["trajopt"] - tb["tvlqr"] - tb["verify"])
