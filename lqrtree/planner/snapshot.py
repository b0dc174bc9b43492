"""What an extension takes of the tree (:class:`Snapshot`): its rows with a funnel and, for walkers,
the links along its chains of pieces (:class:`TreeLinks`); every extension's arguments are sent to
its worker, so this is what crosses processes, once per tree version."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..tree import Tree


@dataclass(frozen=True)
class TreeLinks:
    """What a walker's extension follows along the tree: its flat rows (as :class:`FlatTree`) and,
    per piece, where it hands over (``next_piece``, ``next_index``) and whether by a strike; the
    tree itself only for the rollout certificate (:func:`lqrtree.funnels.fitted.succeeds`), since every
    extension's arguments are pickled to its worker."""

    tree: Tree | None
    offsets: np.ndarray
    t: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    xd0: np.ndarray
    form: np.ndarray     #: the funnels' forms (:attr:`lqrtree.closedloop.chain.FlatRows.form`)
    rho: np.ndarray
    cost: np.ndarray     #: the TVLQR's cost-to-go (a branch's final condition)
    next_piece: np.ndarray
    next_index: np.ndarray
    impact: np.ndarray


@dataclass(frozen=True)
class Snapshot:
    """The rows of the tree with a funnel (x0, the funnels' forms, rho and their flat row numbers
    ``rows``) and, for
    walkers, the ``links`` that :func:`lqrtree.planner.hybrid.advance` follows along the tree."""

    x0: np.ndarray
    form: np.ndarray
    rho: np.ndarray
    rows: np.ndarray
    links: TreeLinks | None = None

    def nearest(self, system, x: np.ndarray, per_level: bool = False) -> int:
        """The snapshot's row nearest ``x`` (an index into its rows): the least V = xbar' F xbar,
        the paper's metric, or (``per_level``, walkers: their funnels differ in size by orders)
        the least V / rho."""
        d = system.wrap(x - self.x0)
        v = np.einsum("ki,kij,kj->k", d, self.form, d)
        return int(np.argmin(v / self.rho if per_level else v))


def snapshot(tree: Tree, with_tree: bool = False) -> Snapshot:
    """What an extension needs of the tree (``with_tree``: and, for walkers, the tree itself, which
    branches certified by rollouts to the goal are run under)."""
    fl = tree.flat()
    rows = np.nonzero(fl.rho > 0)[0]
    if not tree.system.hybrid:
        return Snapshot(fl.x0[rows], fl.form[rows], fl.rho[rows], rows)
    # walkers plan onto a point ahead along the tree, so they need its chains of pieces too
    links = TreeLinks(tree.copy() if with_tree else None,      # a copy: the build's tree grows on
                      fl.offsets, fl.t, fl.x0, fl.u0, fl.xd0, fl.form, fl.rho, fl.cost,
                      np.array([p.next_piece for p in tree.pieces]),
                      np.array([p.next_index for p in tree.pieces]),
                      np.array([p.impact for p in tree.pieces]))
    return Snapshot(fl.x0[rows], fl.form[rows], fl.rho[rows], rows, links)
