"""The certifiers behind one interface (:class:`Certifier`), looked up by the build's verifier name
(:func:`get_verifier`) and funnel shape (:func:`certifier`).  Each one's entry takes a
:class:`~lqrtree.funnels.certificate.Branch` and returns its
:class:`~lqrtree.funnels.certificate.Certificate`: the levels on the TVLQR's S of
:mod:`.sampling`, :mod:`.falsification` (the ``simulation`` verifier) and :mod:`.sos`, composed
through strikes by :mod:`.hybrid`; the fitted forms of :mod:`.fitted`; the level falsified later
by the tree.  A goal's certificates come from here too: a fixed point's level
(:func:`goal_certificate`), a cycle's core (:func:`core_certificate`)."""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..control import GridSolution
from ..systems.base import System
from .certificate import Branch, Certificate
from .falsification import falsified_later, simulation_certificate, simulation_goal_rho
from .fitted import fitted_funnel
from .options import VerifierOptions
from .return_map import cycle_funnel, sos_return_map_level
from .sampling import sampling_certificate, sampling_goal_rho
from .sos import sos_certificate, sos_goal_rho


@dataclass(frozen=True)
class Certifier:
    """One way a branch is certified: the verifier's ``name`` (``BuildOptions.verifier``, the
    command line, report.json), its ``branch`` certificate, a fixed point's level ``goal_rho(sys,
    x0, u0, S, K, opt, rng)``, its certificate in ``words`` (with ``strike_words`` on walkers),
    and, where it has one, its own certificate of a cycle's core (``core(sys, sol, S0, sampled,
    opt)``, besides the return-map sampling every core passes)."""

    name: str
    branch: Callable[[Branch], Certificate]
    goal_rho: Callable[..., float]
    words: str
    strike_words: str = ""
    core: Callable[..., Certificate] | None = None
    #: its branches may start large and be falsified later by the samples they hold, run under the
    #: whole tree (``BuildOptions.tree_falsification``; Reist & Tedrake 2010)
    falsifies_by_tree: bool = False
    #: set on the variants :func:`certifier` picks: falsified later by the tree; fitted (needs the tree)
    later: bool = False
    fitted: bool = False

    def describe(self, sys: System) -> str:
        """The certificate in words for branches of ``sys`` (report.json's ``certificate``)."""
        return self.words + (self.strike_words if sys.hybrid else "")


_VERIFIERS: dict[str, Certifier] = {c.name: c for c in (
    Certifier("sampling", sampling_certificate, sampling_goal_rho,
              "Lyapunov conditions at sampled boundary points", " (the strike by rollouts)"),
    Certifier("simulation", simulation_certificate, simulation_goal_rho,
              "levels falsified by rollouts into the parent's funnel slice", falsifies_by_tree=True),
    Certifier("sos", sos_certificate, lambda sys, x0, u0, S, K, opt, rng: sos_goal_rho(sys, x0, u0, S, K, opt),
              "sums of squares at sampled times", " (the strike by rollouts and SoS)", core=sos_return_map_level))}

#: the verifiers' names, as ``BuildOptions.verifier`` and ``lqrtree build --verifier`` take them
VERIFIERS = tuple(_VERIFIERS)


def get_verifier(name: str) -> Certifier:
    """The verifier called ``name``; ValueError naming the valid ones for any other name."""
    try:
        return _VERIFIERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown verifier {name!r} (choose from {', '.join(VERIFIERS)})") from None


def certifier(sys: System, verifier: str, funnels: str = "riccati", tree_falsification: bool = True) -> Certifier:
    """The certifier of a branch of ``sys`` under a build's verifier, funnel shape (``riccati`` or
    ``fitted``) and ``tree_falsification``: fitted forms on walkers (:mod:`.fitted`); levels
    falsified later by the tree where the verifier allows it (fixed points only: large fresh
    funnels around a gait take every state off it, docs/experiments/retired.md); else the
    verifier's levels on the TVLQR's S."""
    v = get_verifier(verifier)
    if sys.hybrid and funnels == "fitted":
        return replace(v, branch=fitted_funnel, fitted=True,
                       words="fitted forms certified by rollouts into the goal's certified sets", strike_words="")
    if v.falsifies_by_tree and tree_falsification and not sys.hybrid:
        return replace(v, branch=falsified_later, later=True,
                       words="levels falsified by the tree's rollouts (Reist & Tedrake)")
    return v


def goal_certificate(verifier: str, sys: System, x0: np.ndarray, u0: np.ndarray, S: np.ndarray, K: np.ndarray,
                     opt: VerifierOptions, rng: np.random.Generator) -> Certificate:
    """A fixed point's region of attraction under the LQR (S, K): its one level by ``verifier``."""
    return Certificate(verifier, [np.array([get_verifier(verifier).goal_rho(sys, x0, u0, S, K, opt, rng)])])


def core_certificate(verifier: str, sys: System, sol: GridSolution, shaped: GridSolution,
                     opt: VerifierOptions, rng: np.random.Generator) -> Certificate:
    """A limit cycle's core on the form ``shaped.S`` about the gait's TVLQR ``sol``: the return-map
    sampling's level (:func:`lqrtree.funnels.return_map.cycle_funnel`), lowered by the verifier's
    own certificate where it has one (``sos``: :func:`lqrtree.funnels.return_map.sos_return_map_level`)."""
    sampled = cycle_funnel(sys, shaped, opt, rng)
    own = get_verifier(verifier).core
    return sampled if own is None else own(sys, sol, shaped.S[0], sampled, opt)
