"""Chains of funnelled pieces: what a closed loop follows, and what a tree is made of.

A *piece* is one continuous segment's TVLQR grid (:class:`~lqrtree.control.GridSolution`) with
its funnel level rho on that grid; it hands over to ``next_piece`` at grid row ``next_index``
when it ends (through an impact when ``impact``).  A *node* is one trajectory (a run of pieces);
node 0 is the goal.  A fixed point's goal piece is *stationary*: its two identical rows hold the
LQR and its region of attraction.

Storage is flat on purpose: every grid row of every piece is one row of a few big arrays
(:class:`FlatRows`), so that "which funnels hold x", "which funnel is nearest" and the tracking
law's look-ups are vectorised array operations, and a tree file is plain arrays.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..control import GridSolution

#: the GridSolution fields a flat view concatenates (and a tree file stores)
PIECE_FIELDS = ("t", "x0", "u0", "xd0", "S", "Sdot", "K")


@dataclass
class Piece:
    sol: GridSolution
    rho: np.ndarray
    node: int
    next_piece: int = -1
    next_index: int = 0
    impact: bool = False
    stationary: bool = False
    #: the funnel's form on each row, {xbar' form xbar <= rho}, where it was fitted to rollouts
    #: (:mod:`lqrtree.funnels.fitted`); None: the TVLQR cost-to-go ``sol.S`` (the paper's)
    form: np.ndarray | None = None

    @property
    def funnel_form(self) -> np.ndarray:
        return self.sol.S if self.form is None else self.form


@dataclass(frozen=True, eq=False)
class FlatRows:
    """Every grid row of every piece as one row (:meth:`Chain.flat`), R rows in all: the pieces'
    grids (:class:`~lqrtree.control.GridSolution`'s fields) and funnel levels concatenated, with
    where each row comes from and what it is worth.  Read-only: a changed chain makes a new one."""

    t: np.ndarray        #: (R,) time on the row's piece's clock
    x0: np.ndarray       #: (R, n) nominal state
    u0: np.ndarray       #: (R, m) nominal input
    xd0: np.ndarray      #: (R, n) nominal state's velocity
    K: np.ndarray        #: (R, m, n) TVLQR gain
    rho: np.ndarray      #: (R,) funnel level (V <= rho; 0: no funnel)
    piece: np.ndarray    #: (R,) the row's piece
    index: np.ndarray    #: (R,) the row's grid index on its piece
    offsets: np.ndarray  #: (P + 1,) first row of each piece, then R
    tgo: np.ndarray      #: (R,) time to the goal along the chain of pieces (goal rows: 0)
    hw: np.ndarray       #: (R, n) half-widths of the funnel slice's bounding box
    #: (R, n, n) the funnel's form F: the slice is {xbar' F xbar <= rho} (:attr:`Piece.funnel_form`:
    #: the TVLQR's S scaled by a verified level, or a form fitted to rollouts)
    form: np.ndarray
    cost: np.ndarray     #: (R, n, n) the TVLQR's cost-to-go matrix S (V = xbar' S xbar)
    cost_dot: np.ndarray  #: (R, n, n) its time derivative


def half_widths(S: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Axis-aligned half-widths of the ellipsoids {xbar' S xbar <= rho}: sqrt(rho * diag(S^-1))."""
    return np.sqrt(np.maximum(rho, 0.0)[..., None] * np.diagonal(np.linalg.inv(S), axis1=-2, axis2=-1))


class Chain:
    """Pieces that hand over to one another down to a goal: a tree, or the few pieces a verifier
    runs closed loops along.  ``goal``: the goal the chain ends in (:mod:`lqrtree.goal`: its
    certified sets and success test), where one is needed to judge a run."""

    #: how the look-up orders the funnels that hold a state: by the least cost-to-go V (funnels
    #: that start large and are falsified) instead of the least time to go (certified funnels)
    by_cost: bool = False
    #: branch funnels certified by rollouts down their chain: a loop that enters one stays on it
    commit: bool = False

    def __init__(self, system, pieces: list[Piece] | None = None, goal=None):
        self.system = system
        self.pieces = list(pieces or [])
        self.goal = goal
        self._flat = None

    @classmethod
    def loop(cls, system, sol: GridSolution, rho: np.ndarray, goal=None) -> "Chain":
        """One piece that hands over to itself through its impact (a limit cycle)."""
        return cls(system, [Piece(sol, np.asarray(rho, float), 0, next_piece=0, next_index=0, impact=True)], goal)

    @classmethod
    def strike(cls, system, A: GridSolution, rhoA: np.ndarray, B: GridSolution, rhoB: np.ndarray) -> "Chain":
        """Piece A ending in an impact, then piece B (which stays at its end): a strike's check."""
        return cls(system, [Piece(A, rhoA, 0, next_piece=1, next_index=0, impact=True),
                            Piece(B, rhoB, 0, next_piece=1, next_index=len(B.t) - 1)])

    @property
    def n_nodes(self) -> int:
        return 1 + max((p.node for p in self.pieces), default=0)

    def changed(self) -> None:
        """Forget the flat view (call after changing a piece's rho in place)."""
        self._flat = None

    def add_node(self, sols: list[GridSolution], rhos: list[np.ndarray], parent_entry: int,
                 impacts: list[bool] | None = None, forms: list[np.ndarray | None] | None = None) -> int:
        """Append a trajectory whose last piece ends at flat row ``parent_entry`` (``forms``: the
        pieces' fitted funnel forms, :attr:`Piece.form`)."""
        node = self.n_nodes
        fl = self.flat()
        p_piece, p_index = fl.piece[parent_entry], fl.index[parent_entry]
        first = len(self.pieces)
        impacts = impacts or [False] * (len(sols) - 1)
        forms = forms or [None] * len(sols)
        for i, (sol, rho) in enumerate(zip(sols, rhos)):
            last = i == len(sols) - 1
            self.pieces.append(Piece(sol, np.asarray(rho, float), node,
                                     next_piece=int(p_piece) if last else first + i + 1,
                                     next_index=int(p_index) if last else 0,
                                     impact=False if last else bool(impacts[i]), form=forms[i]))
        self._flat = None
        return node

    def down_from(self, row: int) -> tuple["Chain", int]:
        """The chain a closed loop started at flat ``row`` can ever use without a look-up: the
        goal's pieces and the pieces from row's piece down its chain to the goal, and the row's
        index in it."""
        fl = self.flat()
        p, idx = int(fl.piece[row]), int(fl.index[row])
        keep = [i for i, q in enumerate(self.pieces) if q.node == 0]
        q = p
        while self.pieces[q].node != 0 and q not in keep:
            keep.append(q)
            q = self.pieces[q].next_piece
        new = {old: i for i, old in enumerate(keep)}
        pieces = [replace(self.pieces[i], next_piece=new[self.pieces[i].next_piece]) for i in keep]
        offs = np.cumsum([0] + [len(q.sol.t) for q in pieces])
        sub = Chain(self.system, pieces, self.goal)
        sub.by_cost, sub.commit = self.by_cost, self.commit
        return sub, int(offs[new[p]] + idx)

    # ---- flat view ------------------------------------------------------------------------
    def flat(self) -> FlatRows:
        """Concatenated rows of all pieces (cached until the chain changes)."""
        if self._flat is not None:
            return self._flat
        offs = np.cumsum([0] + [len(p.sol.t) for p in self.pieces])
        cat = {k: np.concatenate([getattr(p.sol, k) for p in self.pieces]) for k in PIECE_FIELDS}
        cat["cost"], cat["cost_dot"] = cat.pop("S"), cat.pop("Sdot")
        form = cat["cost"]
        if any(p.form is not None for p in self.pieces):
            form = np.concatenate([p.funnel_form for p in self.pieces])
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
        self._flat = FlatRows(**cat, rho=rho, piece=piece, index=index, offsets=offs, tgo=tgo,
                              hw=half_widths(form, rho), form=form)
        return self._flat

    # ---- queries ----------------------------------------------------------------------------
    def values(self, x: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """V of state x at the given flat rows (all rows by default)."""
        fl = self.flat()
        rows = slice(None) if rows is None else rows
        d = self.system.wrap(np.asarray(x, float) - fl.x0[rows])
        return np.einsum("ki,kij,kj->k", d, fl.form[rows], d)

    def containing(self, x: np.ndarray) -> np.ndarray:
        """Flat rows whose funnel slice contains x (box prefilter, then the quadratic form)."""
        fl = self.flat()
        d = np.abs(self.system.wrap(np.asarray(x, float) - fl.x0))
        cand = np.nonzero(np.all(d <= fl.hw, axis=1))[0]
        if len(cand) == 0:
            return cand
        return cand[self.values(x, cand) <= fl.rho[cand]]

    def horizon(self) -> float:
        """How long a closed loop from anywhere on the chain is run to judge it: the longest time
        to the goal, then the goal's settling time (its promise), and a second more; at least
        the system's evaluation horizon."""
        tgo = float(np.max(self.flat().tgo)) if self.pieces else 0.0
        settle = self.system.settle_s if self.goal is None else self.goal.settle_s(self.system)
        return max(self.system.eval_horizon_s, tgo + settle + 1.0)
