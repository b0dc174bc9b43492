"""Pictures: the tree's funnels in the phase plane(s), a rollout over them, and animations."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from .tree import Tree  # noqa: E402

_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 48)), np.sin(np.linspace(0, 2 * np.pi, 48))], 1)


def slice_polygons(S: np.ndarray, rho: np.ndarray, x0: np.ndarray, i: int, j: int) -> np.ndarray:
    """Ellipse slices {xbar: xbar_ij' S_ij xbar_ij <= rho, other coordinates nominal}: (G, 48, 2)."""
    Sij = S[:, [i, j]][:, :, [i, j]]
    L = np.linalg.cholesky(Sij)
    pts = np.einsum("gij,kj->gki", np.swapaxes(np.linalg.inv(L), 1, 2), _CIRCLE)
    return x0[:, None, [i, j]] + np.sqrt(np.maximum(rho, 0))[:, None, None] * pts


def _window(sys, k: int) -> tuple[float, float] | None:
    """Plot window [goal - pi, goal + pi) of a wrapped angle coordinate (None if not wrapped)."""
    if not sys.wrap_mask[k]:
        return None
    c = sys.x_goal[k] if sys.x_goal is not None else 0.0
    return c - np.pi, c + np.pi


def _copies(sys, xy: np.ndarray, i: int, j: int) -> list[np.ndarray]:
    """Copies of xy shifted by whole turns in the wrapped coordinates, covering the window."""
    shifts = [[0.0], [0.0]]
    for c, k in ((0, i), (1, j)):
        w = _window(sys, k)
        if w is not None:
            lo, hi = np.nanmin(xy[..., c]), np.nanmax(xy[..., c])
            turns = range(int(np.floor((w[0] - hi) / (2 * np.pi))), int(np.ceil((w[1] - lo) / (2 * np.pi))) + 1)
            shifts[c] = [2 * np.pi * t for t in turns]
    out = []
    for a in shifts[0]:
        for b in shifts[1]:
            out.append(xy + np.array([a, b]))
    return out


def _set_window(ax, sys, i: int, j: int, extra: np.ndarray | None = None) -> None:
    """Wrapped angles show one turn; other coordinates the sampled region with a quarter of its
    width around it (and ``extra`` points, e.g. a rollout): funnels that are estimates, not
    proofs, can reach far beyond what was tested, and would otherwise fill the figure."""
    for c, (k, setter) in enumerate(((i, ax.set_xlim), (j, ax.set_ylim))):
        w = _window(sys, k)
        if w is None:
            lo, hi = sys.sample_region.low[k], sys.sample_region.high[k]
            pad = 0.25 * (hi - lo)
            w = (lo - pad, hi + pad)
            if extra is not None and np.isfinite(extra[:, c]).any():
                w = (min(w[0], np.nanmin(extra[:, c])), max(w[1], np.nanmax(extra[:, c])))
        setter(*w)


def draw_funnels(ax, tree: Tree, i: int, j: int, color="tab:blue", alpha=0.12, stride: int = 1):
    sys = tree.system
    polys, lines = [], []
    for p in tree.pieces:
        keep = np.nonzero(p.rho > 0)[0][::stride]
        if len(keep) == 0:
            continue
        poly = slice_polygons(p.funnel_form[keep], p.rho[keep], p.sol.x0[keep], i, j)
        for c in _copies(sys, poly, i, j):
            polys.extend(c)
        lines.extend(_copies(sys, p.sol.x0[:, [i, j]], i, j))
    ax.add_collection(PolyCollection(polys, facecolors=color, edgecolors="none", alpha=alpha))
    for ln in lines:
        ax.plot(ln[:, 0], ln[:, 1], color="k", lw=0.6, alpha=0.7)
    t, xg, _ = tree.goal_trajectory()
    ax.plot(xg[:, i], xg[:, j], "r*" if len(xg) == 1 else "r-", ms=10, lw=2, label="goal")
    ax.set_xlabel(sys.state_names[i])
    ax.set_ylabel(sys.state_names[j])
    ax.autoscale_view()
    _set_window(ax, sys, i, j)


def plot_tree(tree: Tree, path: str) -> None:
    """Funnels (shaded ellipse slices) and nominal trajectories in each phase plane, PNG."""
    sys = tree.system
    planes = sys.phase_planes
    fig, axes = plt.subplots(1, len(planes), figsize=(6.5 * len(planes), 5.5), squeeze=False)
    for ax, (i, j) in zip(axes[0], planes):
        draw_funnels(ax, tree, i, j)
        lo, hi = sys.sample_region.low, sys.sample_region.high
        for xy in _copies(sys, np.array([[lo[i], lo[j]]]), i, j):
            ax.add_patch(plt.Rectangle(tuple(xy[0]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ls="--",
                                       color="gray", lw=0.8))
        _set_window(ax, sys, i, j)
    rep = tree.meta.get("build_report", {})
    fig.suptitle(f"{sys.name}: {tree.n_nodes} nodes, verifier {rep.get('verifier', '?')}, "
                 f"{rep.get('samples', '?')} samples")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_rollout(tree: Tree, roll, path: str, k: int = 0) -> None:
    """A closed-loop trajectory over the tree's funnels, and its states and input in time."""
    sys = tree.system
    planes = sys.phase_planes
    fig, axes = plt.subplots(2, max(2, len(planes)), figsize=(6.5 * max(2, len(planes)), 10), squeeze=False)
    x = roll.x[k]
    for ax, (i, j) in zip(axes[0], planes):
        draw_funnels(ax, tree, i, j, alpha=0.08, stride=2)
        xy = x[:, [i, j]]
        for c, idx in ((0, i), (1, j)):
            w = _window(sys, idx)
            if w is not None:
                xy[:, c] = (xy[:, c] - w[0]) % (2 * np.pi) + w[0]
                # break the line where it wraps round
                jumps = np.nonzero(np.abs(np.diff(xy[:, c])) > np.pi)[0]
                xy = np.insert(xy, jumps + 1, np.nan, axis=0)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:orange", lw=1.5, label="closed loop")
        ax.plot(xy[0, 0], xy[0, 1], "go", label="start")
        _set_window(ax, sys, i, j, extra=xy)
        ax.legend(loc="best", fontsize=8)
    for ax in axes[0, len(planes):]:
        ax.set_visible(False)
    ax = axes[1, 0]
    for c in range(sys.n):
        ax.plot(roll.t, x[:, c], label=sys.state_names[c])
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    ax.plot(roll.t, roll.u[k], color="tab:red")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(", ".join(sys.input_names))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def animate_rollout(tree: Tree, roll, path: str, k: int = 0, fps: int = 25) -> None:
    """GIF of the system's motion (pendulum, cart-pole, compass gait)."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    sys = tree.system
    dt = roll.t[1] - roll.t[0]
    every = max(1, int(round(1.0 / (fps * dt))))
    frames = roll.x[k, ::every]
    fig, ax = plt.subplots(figsize=(5, 5))
    draw = sys.draw

    def update(f):
        ax.clear()
        draw(ax, frames[f])
        ax.set_title(f"t = {f * every * dt:.2f} s")
        return []

    anim = FuncAnimation(fig, update, frames=len(frames), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)


def plot_cycle(sys, sol, rho, path: str, title: str = "") -> None:
    """The limit cycle in both legs' phase planes (swing red, stance blue), funnel slices shaded."""
    fig, ax = plt.subplots(figsize=(7, 5.5))
    for (i, j), color in zip(sys.phase_planes, ("tab:red", "tab:blue")):
        keep = np.nonzero(rho > 0)[0]
        if len(keep):
            poly = slice_polygons(sol.S[keep], rho[keep], sol.x0[keep], i, j)
            ax.add_collection(PolyCollection(list(poly), facecolors="0.5", edgecolors="none", alpha=0.25))
        ax.plot(sol.x0[:, i], sol.x0[:, j], color=color, lw=2, label=sys.state_names[i].replace("theta_", ""))
        ax.plot(sol.x0[::4, i], sol.x0[::4, j], ".", color=color, ms=4)
    ax.set_xlabel("theta [rad]")
    ax.set_ylabel("thetadot [rad/s]")
    ax.legend()
    ax.set_title(title + ("" if np.any(rho > 0) else "\n(no certified funnel)"), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
