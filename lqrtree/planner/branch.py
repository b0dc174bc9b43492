"""A branch's certificate by the build's options (:func:`certify_branch`), from the certifier that
:func:`lqrtree.funnels.verifiers.certifier` picks: the verifier's levels (``sampling``, ``sos``,
``simulation``: falsified by rollouts into the parent's slice), for the ``simulation`` verifier
on fixed points a large level falsified later by the tree's samples, or on walkers with
``funnels="fitted"`` forms fitted to the branch's rollouts (:mod:`lqrtree.funnels.fitted`)."""
from __future__ import annotations

import time

import numpy as np

from ..control import GridSolution
from ..funnels.certificate import Branch, Certificate
from ..funnels.verifiers import Certifier, certifier
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .options import BuildOptions
from .report import Extension, Outcome


def certifier_of(sys: System, opts: BuildOptions) -> Certifier:
    """The certifier of ``sys``'s branches under ``opts``."""
    return certifier(sys, opts.verifier, opts.funnels, opts.tree_falsification)


def certify_branch(sys: System, sols: list[GridSolution], rho_end: float, opts: BuildOptions,
                   rng: np.random.Generator, stop: StopCondition = NEVER, tree=None, target: int = -1) -> Certificate:
    """The certificate of the branch ``sols`` (its TVLQR pieces, ending in the set of level
    ``rho_end``; fitted funnels: at flat row ``target`` of ``tree``) by the build's certifier."""
    return certifier_of(sys, opts).branch(Branch(sys, list(sols), rho_end, rng, opts.verifier_options, stop, tree,
                                                 target, opts.walker.fitted))


def certified_extension(sys: System, sols: list[GridSolution], rho_end: float, opts: BuildOptions,
                        rng: np.random.Generator, stop: StopCondition, parent_row: int, tm: dict,
                        tree=None) -> Extension:
    """The extension by the branch ``sols`` ending at flat row ``parent_row``, by its certificate
    (:func:`certify_branch`; ``tm["verify"]`` its time): added with its funnels, empty where it
    starts, or failed verification (a numerically failed program rejects the branch, not the
    build)."""
    t = time.perf_counter()
    try:
        cert = certify_branch(sys, sols, rho_end, opts, rng, stop, tree, parent_row)
    except Exception as exc:
        tm["verify"] = time.perf_counter() - t
        return Extension(False, Outcome.VERIFICATION, timings=tm, detail=f"{type(exc).__name__}: {exc}")
    tm["verify"] = time.perf_counter() - t
    if not cert.rhos[0][0] > opts.verifier_options.rho_floor:
        return Extension(False, Outcome.EMPTY, timings=tm)
    return Extension(True, Outcome.ADDED, list(sols), cert.rhos, int(parent_row), tm, forms=cert.forms)


def falsifies(sys: System, opts: BuildOptions) -> bool:
    """Branches falsified later by the tree's samples (see ``BuildOptions.tree_falsification``)."""
    return certifier_of(sys, opts).later


def to_goal(sys: System, opts: BuildOptions) -> bool:
    """Walkers' branches fitted to their rollouts and certified by rollouts to the goal."""
    return certifier_of(sys, opts).fitted


def certificate(sys: System, opts: BuildOptions) -> str:
    """The words of the certificate a branch of ``sys`` gets under ``opts`` (report.json's
    ``certificate``): every accepted combination of verifier and funnels names its own."""
    return certifier_of(sys, opts).describe(sys)
