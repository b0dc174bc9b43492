"""Funnels {x : xbar' S(t) xbar <= rho(t)}, xbar = x - x0(t) on a TVLQR grid: their geometry
(points on and in the ellipsoids, directions) and the closed loop's V-dot that the Lyapunov
verifiers test.  rho is piecewise linear between grid times; how it is certified is the
verifiers' (:mod:`lqrtree.funnels.verifiers`)."""
from __future__ import annotations

import numpy as np

from ..systems.base import System


def region_scale(sys: System) -> np.ndarray:
    """The sampling region's margins D per coordinate (a walker's ``REGION_MARGIN``; ones where a
    system has none): the unit in which sets fitted around a nominal are measured."""
    return np.asarray(getattr(sys, "REGION_MARGIN", np.ones(sys.n)), float)


def closed_loop_vdot(sys: System, xbar: np.ndarray, x0: np.ndarray, u0: np.ndarray,
                     xd0: np.ndarray, S: np.ndarray, Sdot: np.ndarray, K: np.ndarray) -> np.ndarray:
    """dV/dt = 2 xbar' S (f(x0 + xbar, sat(u0 - K xbar)) - xd0) + xbar' Sdot xbar, true dynamics,
    saturation included.  Shapes broadcast over leading dims; xbar (..., n)."""
    u = sys.saturate(u0 - np.einsum("...ij,...j->...i", K, xbar))
    xdot = sys.f(x0 + xbar, u) - xd0
    return (2 * np.einsum("...i,...ij,...j->...", xbar, S, xdot)
            + np.einsum("...i,...ij,...j->...", xbar, Sdot, xbar))


def unit_directions(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """Directions on the unit sphere: evenly spaced on the circle for n = 2, random otherwise,
    always with the coordinate axes (+/-) included so that no principal direction is missed."""
    if n == 2:
        a = np.linspace(0, 2 * np.pi, count, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], axis=1)
    z = rng.standard_normal((count, n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    return np.concatenate([np.eye(n), -np.eye(n), z])


def boundary_points(S: np.ndarray, rho: float | np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Points xbar with xbar' S xbar = rho along the given unit directions (..., k, n)."""
    L = np.linalg.cholesky(S)                      # S = L L'
    # xbar = sqrt(rho) L^{-T} z  gives xbar' L L' xbar = rho |z|^2
    Linv_T = np.swapaxes(np.linalg.inv(L), -1, -2)
    pts = np.einsum("...ij,kj->...ki", Linv_T, dirs)
    return np.sqrt(np.asarray(rho))[..., None, None] * pts


def ellipsoid_samples(S: np.ndarray, rho: float, k: int, rng: np.random.Generator) -> np.ndarray:
    """k points uniformly distributed in {xbar' S xbar <= rho}."""
    n = S.shape[0]
    z = rng.standard_normal((k, n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    r = rng.uniform(size=(k, 1)) ** (1.0 / n)
    L = np.linalg.cholesky(S)
    return np.sqrt(rho) * np.linalg.solve(L.T, (r * z).T).T
