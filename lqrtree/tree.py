"""The LQR-tree: funnelled pieces of trajectories pointing, piece by piece, at the goal.

Storage is flat on purpose: every grid point of every piece is one row of a few big arrays
(nominal state, S, rho, ...), so that "is x in some funnel", "which funnel is nearest" and the
policy's look-up are vectorised array operations, and the file is plain arrays plus JSON.

A *piece* is one continuous segment with its TVLQR grid and funnel; it hands over to
``next_piece`` at grid index ``next_index`` when it ends (through an impact when ``impact``).
A *node* is one trajectory of the tree (a chain of pieces); node 0 is the goal.  For a fixed-point
goal, piece 0 is *stationary*: its two identical rows hold the LQR and the region of attraction.
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field, replace

import numpy as np

from . import __version__
from .control import GridSolution
from .funnel import half_widths
from .systems import System, get_system

FORMAT = "lqrtree-tree"
FORMAT_VERSION = 1
_PIECE_FIELDS = ("t", "x0", "u0", "xd0", "S", "Sdot", "K")


class TreeFileError(ValueError):
    """A tree file that is missing, truncated, corrupted or not ours."""


@dataclass(frozen=True, eq=False)
class FlatTree:
    """Every grid point of every piece as one row (:meth:`Tree.flat`), R rows in all: the pieces'
    grids (:class:`~lqrtree.control.GridSolution`'s fields) and funnel levels concatenated, with
    where each row comes from and what it is worth.  Read-only: a changed tree makes a new one."""

    t: np.ndarray        #: (R,) time on the row's piece's clock
    x0: np.ndarray       #: (R, n) nominal state
    u0: np.ndarray       #: (R, m) nominal input
    xd0: np.ndarray      #: (R, n) nominal state's velocity
    S: np.ndarray        #: (R, n, n) TVLQR cost-to-go matrix
    Sdot: np.ndarray     #: (R, n, n) its time derivative
    K: np.ndarray        #: (R, m, n) TVLQR gain
    rho: np.ndarray      #: (R,) funnel level (V <= rho; 0: no funnel)
    piece: np.ndarray    #: (R,) the row's piece
    index: np.ndarray    #: (R,) the row's grid index on its piece
    offsets: np.ndarray  #: (P + 1,) first row of each piece, then R
    tgo: np.ndarray      #: (R,) time to the goal along the chain of pieces (goal rows: 0)
    hw: np.ndarray       #: (R, n) half-widths of the funnel slice's bounding box


@dataclass
class Piece:
    sol: GridSolution
    rho: np.ndarray
    node: int
    next_piece: int = -1
    next_index: int = 0
    impact: bool = False
    stationary: bool = False


@dataclass
class Tree:
    system: System
    pieces: list[Piece] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    #: limit-cycle goals: (S on the goal piece's grid, level) of the cycle's invariant core, where
    #: success is judged; the goal piece's own funnel is its (larger) basin.  None: the goal funnel
    core: tuple[np.ndarray, float] | None = None
    #: phase-indexed walker goals: the transverse basin (lqrtree.funnels.transverse) the goal
    #: piece's rows stand for; its core is where success is judged.  None: time-indexed goal
    transverse: object = None

    def __post_init__(self):
        self._flat = None

    # ---- construction ------------------------------------------------------------------
    def copy(self) -> "Tree":
        """A tree to grow or falsify on its own: fresh funnel levels and metadata; the nominals and
        gains (never changed once made) are shared."""
        return Tree(self.system, [replace(p, rho=p.rho.copy()) for p in self.pieces], dict(self.meta),
                    self.core, self.transverse)

    @property
    def n_nodes(self) -> int:
        return 1 + max((p.node for p in self.pieces), default=0)

    def add_node(self, sols: list[GridSolution], rhos: list[np.ndarray], parent_entry: int,
                 impacts: list[bool] | None = None) -> int:
        """Append a trajectory whose last piece ends at flat row ``parent_entry`` of the tree."""
        node = self.n_nodes
        fl = self.flat()
        p_piece, p_index = fl.piece[parent_entry], fl.index[parent_entry]
        first = len(self.pieces)
        impacts = impacts or [False] * (len(sols) - 1)
        for i, (sol, rho) in enumerate(zip(sols, rhos)):
            last = i == len(sols) - 1
            self.pieces.append(Piece(sol, np.asarray(rho, float), node,
                                     next_piece=int(p_piece) if last else first + i + 1,
                                     next_index=int(p_index) if last else 0,
                                     impact=False if last else bool(impacts[i])))
        self._flat = None
        return node

    # ---- flat view ------------------------------------------------------------------------
    def flat(self) -> FlatTree:
        """Concatenated rows of all pieces (cached until the tree changes)."""
        if self._flat is not None:
            return self._flat
        offs = np.cumsum([0] + [len(p.sol.t) for p in self.pieces])
        cat = {k: np.concatenate([getattr(p.sol, k) for p in self.pieces]) for k in _PIECE_FIELDS}
        rho = np.concatenate([p.rho for p in self.pieces])
        piece = np.concatenate([np.full(len(p.sol.t), i) for i, p in enumerate(self.pieces)])
        index = np.concatenate([np.arange(len(p.sol.t)) for p in self.pieces])
        # time to the goal along the chain of pieces (goal pieces have 0); a node's parent is
        # older and a node's pieces hand over forwards, so one pass in this order suffices
        end_tgo = np.zeros(len(self.pieces))
        order = sorted(range(len(self.pieces)), key=lambda i: (self.pieces[i].node, -i))
        tgo = np.zeros(len(rho))
        for i in order:
            p = self.pieces[i]
            if p.node == 0:
                continue
            q = self.pieces[p.next_piece]
            end_tgo[i] = 0.0 if q.node == 0 else q.sol.t[-1] - q.sol.t[p.next_index] + end_tgo[p.next_piece]
            tgo[offs[i]:offs[i + 1]] = p.sol.t[-1] - p.sol.t + end_tgo[i]
        self._flat = FlatTree(**cat, rho=rho, piece=piece, index=index, offsets=offs, tgo=tgo,
                              hw=half_widths(cat["S"], rho))
        return self._flat

    # ---- queries ----------------------------------------------------------------------------
    def values(self, x: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """V of state x at the given flat rows (all rows by default)."""
        fl = self.flat()
        rows = slice(None) if rows is None else rows
        d = self.system.wrap(np.asarray(x, float) - fl.x0[rows])
        return np.einsum("ki,kij,kj->k", d, fl.S[rows], d)

    def containing(self, x: np.ndarray) -> np.ndarray:
        """Flat rows whose funnel slice contains x (box prefilter, then the quadratic form)."""
        fl = self.flat()
        d = np.abs(self.system.wrap(np.asarray(x, float) - fl.x0))
        cand = np.nonzero(np.all(d <= fl.hw, axis=1))[0]
        if len(cand) == 0:
            return cand
        return cand[self.values(x, cand) <= fl.rho[cand]]

    def exclude(self, x: np.ndarray, factor: float = 0.99) -> int:
        """Shrink every branch's funnel slice that holds x to ``factor`` times V there, so that
        none holds it any more (falsification by a failed rollout); returns how many shrank.
        The goal's funnel keeps its own certificate: success is judged by it."""
        fl = self.flat()
        rows = self.containing(x)
        rows = rows[[self.pieces[p].node != 0 for p in fl.piece[rows]]] if len(rows) else rows
        V = self.values(x, rows)
        for r, v in zip(rows, V):
            self.pieces[fl.piece[r]].rho[fl.index[r]] = factor * v
        self._flat = None
        return len(rows)

    def contains(self, x: np.ndarray) -> bool:
        """True when x lies in a verified funnel (at some time of some branch).  Funnels falsified
        by the tree's rollouts (simulation verifier) were tested only at states of the sampling
        region, so outside it they claim nothing.  A state that cannot physically occur (a
        walker's swing foot below the ground in front) is in no funnel: the ellipsoids of a
        pre-impact piece reach across the guard, but the mode's dynamics end there."""
        if not self.system.admissible(np.asarray(x, float)):
            return False
        if self.transverse is not None and self.transverse.contains(self.system, np.asarray(x, float))[0]:
            return True
        if self.meta.get("lookup") == "cost_to_go":
            xw = self.system.wrap(np.asarray(x, float))
            if not self.system.sample_region.contains(xw):
                return False
        return len(self.containing(x)) > 0

    def nearest(self, x: np.ndarray) -> int:
        """Flat row minimising the TVLQR cost-to-go metric V(x, t) over rows with a funnel."""
        fl = self.flat()
        v = self.values(x)
        v[fl.rho <= 0] = np.inf
        return int(np.argmin(v))

    def controller(self, root_only: bool = False, entry: bool | None = None):
        """The tree's policy ``ctrl(t, x)`` (``root_only``: the goal's controller alone;
        ``entry``: states in no funnel choose theirs by simulation, :mod:`lqrtree.entry`; None:
        the system's default, ``System.outside_fallback == "simulation"``)."""
        from .policy import TreeController
        return TreeController(self, root_only=root_only, entry=entry)

    def goal_trajectory(self):
        """(t_k, x_k, u_k): the fixed point (one sample) or the limit cycle over one period."""
        goal = [p for p in self.pieces if p.node == 0]
        if goal[0].stationary:
            s = goal[0].sol
            return s.t[:1].copy(), s.x0[:1].copy(), s.u0[:1].copy()
        t = np.concatenate([p.sol.t for p in goal])
        return t, np.concatenate([p.sol.x0 for p in goal]), np.concatenate([p.sol.u0 for p in goal])

    # ---- files ------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write plain arrays plus JSON metadata, atomically (temporary file, then rename).  The
        metadata names the system and holds its constructor parameters (:meth:`System.params`):
        :func:`load` rebuilds the model the funnels were verified on, not the defaults."""
        path = os.fspath(path)
        if os.path.isdir(path):
            path = os.path.join(path, "tree.npz")
        fl = self.flat()
        arrays = {k: getattr(fl, k) for k in _PIECE_FIELDS}
        arrays["rho"] = fl.rho
        arrays["offsets"] = fl.offsets
        arrays["piece_table"] = np.array(
            [[p.node, p.next_piece, p.next_index, int(p.impact), int(p.stationary)] for p in self.pieces],
            dtype=np.int64).reshape(-1, 5)
        meta = dict(self.meta, format=FORMAT, format_version=FORMAT_VERSION, version=__version__,
                    system=self.system.name, system_params=self.system.params())
        if self.core is not None:
            arrays["goal_core_S"] = np.asarray(self.core[0], float)
            meta["goal_core_level"] = float(self.core[1])
        if self.transverse is not None:
            from .funnels.transverse import basin_arrays, basin_info
            arrays.update(basin_arrays(self.transverse))
            meta["goal_transverse"] = basin_info(self.transverse)
        arrays["metadata"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        d = os.path.dirname(os.path.abspath(path))
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".tree-", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, umask_mode())        # mkstemp's 0600 would hide the file from a group
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def umask_mode() -> int:
    """The permissions open() gives a new file under the process's umask (0644 under 022)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def load(path: str | os.PathLike) -> Tree:
    """Load a tree file (or a directory holding tree.npz); never executes code from it."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "tree.npz")
    if not os.path.isfile(path):
        raise TreeFileError(f"no tree file at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise TreeFileError(f"{path} is not a readable tree file ({type(exc).__name__}: {exc})") from None
    try:
        meta = json.loads(bytes(data["metadata"]).decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise TreeFileError(f"{path} has no valid lqrtree metadata") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise TreeFileError(f"{path} is not an lqrtree tree file")
    if meta.get("format_version") != FORMAT_VERSION:
        raise TreeFileError(f"{path} has tree format version {meta.get('format_version')}, "
                            f"this lqrtree reads version {FORMAT_VERSION}")
    try:
        system = _system(meta)
        offs = _array(data, "offsets", np.integer, (None,))
        if len(offs) < 2 or offs[0] != 0 or np.any(np.diff(offs) < 1):
            raise TreeFileError("piece offsets are malformed")
        table = _array(data, "piece_table", np.integer, (len(offs) - 1, 5))
        n, m = system.n, system.m
        G = int(offs[-1])
        shapes = {"t": (G,), "x0": (G, n), "u0": (G, m), "xd0": (G, n), "S": (G, n, n),
                  "Sdot": (G, n, n), "K": (G, m, n), "rho": (G,)}
        for k, shp in shapes.items():
            _array(data, k, np.floating, shp)
        _check_links(table, np.diff(offs))
        pieces = []
        for i, (node, nxt, nidx, imp, stat) in enumerate(table):
            a, b = offs[i], offs[i + 1]
            sol = GridSolution(*(data[k][a:b] for k in _PIECE_FIELDS))
            pieces.append(Piece(sol, data["rho"][a:b], int(node), int(nxt), int(nidx), bool(imp), bool(stat)))
        core = None
        if "goal_core_S" in data:
            cS, cl = data["goal_core_S"], meta.get("goal_core_level")
            if (cS.shape != (offs[1], n, n) or not np.issubdtype(cS.dtype, np.floating)
                    or not np.all(np.isfinite(cS)) or isinstance(cl, bool)
                    or not isinstance(cl, (int, float)) or not cl > 0):
                raise TreeFileError("the goal's core is malformed")
            core = (cS, float(cl))
        transverse = None
        if "tv_t" in data:
            from .funnels.transverse import basin_from_arrays
            transverse = basin_from_arrays(data, meta.get("goal_transverse", {}))
            if len(transverse.core.frame.t) != offs[1]:
                raise TreeFileError("the goal's transverse funnel is malformed")
    except KeyError as exc:
        raise TreeFileError(f"{path}: missing entry {exc}") from None
    except ValueError as exc:            # TreeFileError included: name the file
        raise TreeFileError(f"{path}: {exc}") from None
    meta = {k: v for k, v in meta.items() if k not in ("format", "format_version", "goal_core_level", "goal_transverse")}
    return Tree(system, pieces, meta, core, transverse)


def _system(meta: dict) -> System:
    """The model the tree was built on: its registry name with the stored parameters (files
    written before parameters were stored hold the defaults)."""
    name, params = meta["system"], meta.get("system_params", {})
    try:
        if not isinstance(params, dict):
            raise ValueError(f"parameters must be a mapping, got {type(params).__name__}")
        return get_system(name, **params)
    except (TypeError, ValueError) as exc:
        raise TreeFileError(f"system {name!r} cannot be rebuilt: {exc}") from None


def _array(data: dict, key: str, kind, shape: tuple) -> np.ndarray:
    """data[key], checked: numeric of ``kind``, of ``shape`` (None: any length) and finite."""
    a = data[key]
    if (not np.issubdtype(a.dtype, kind) or a.ndim != len(shape)
            or any(s is not None and s != d for s, d in zip(shape, a.shape))
            or not np.all(np.isfinite(a))):
        raise TreeFileError(f"array {key!r} is malformed (dtype {a.dtype}, shape {a.shape})")
    return a


def _check_links(table: np.ndarray, lengths: np.ndarray) -> None:
    """Piece links that every query can follow: nodes numbered from the goal (0) in the order
    they were added, each piece handing over to an existing row of an older node (or of a later
    piece of its own node), flags 0 or 1.  A link out of the table, or one that loops, would
    otherwise surface as an IndexError or a wrong time-to-go deep in the policy."""
    node, nxt, nidx, imp, stat = table.T
    P = len(table)
    if node[0] != 0 or np.any(node < 0) or np.any(np.diff(node) < 0) or np.any(np.diff(node) > 1):
        raise TreeFileError("piece table: nodes must count up from the goal (0) in order")
    if np.any((imp != 0) & (imp != 1)) or np.any((stat != 0) & (stat != 1)):
        raise TreeFileError("piece table: impact and stationary flags must be 0 or 1")
    if np.any(nxt < 0) or np.any(nxt >= P):
        raise TreeFileError(f"piece table: next_piece out of range 0..{P - 1}")
    if np.any(nidx < 0) or np.any(nidx >= lengths[nxt]):
        raise TreeFileError("piece table: next_index beyond the grid of its next piece")
    branch = node > 0
    forward = (node[nxt] < node) | ((node[nxt] == node) & (nxt > np.arange(P)))
    if np.any(branch & ~forward):
        raise TreeFileError("piece table: a branch piece must hand over to an older node or "
                            "to a later piece of its own")
    if np.any(stat[branch] != 0):
        raise TreeFileError("piece table: only the goal's piece can be stationary")
