"""What every certifier is handed for a branch (:class:`Branch`) and returns (:class:`Certificate`,
with what it saw: :class:`Stats`); the registry that picks a certifier is :mod:`.verifiers`."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..control import GridSolution
from ..stopping import NEVER, StopCondition
from ..systems.base import System
from .options import FittedOptions, VerifierOptions


@dataclass(frozen=True)
class Stats:
    """What a certifier saw, where it counts it (0 where it does not)."""

    states: int = 0        #: test states run (rollouts) or checked
    failed: int = 0        #: of them, the ones that failed
    rounds: int = 0        #: rounds, levels or programs tried
    blocks: int = 0        #: blocks of rows fitted (fitted funnels), and of them certified
    certified: int = 0
    solver_failures: int = 0


@dataclass(frozen=True)
class Certificate:
    """A funnel's certificate: its level on each piece's grid (``rhos``), the forms where they were
    fitted (None: the TVLQR's S), the certifier's words and what it saw.  ``periods``: within how
    many periods its set promises the goal's core (a cycle's basin; 0: no such promise)."""

    certifier: str
    rhos: list[np.ndarray]
    forms: list[np.ndarray] | None = None
    stats: Stats = Stats()
    periods: int = 0

    @property
    def level(self) -> float:
        """The smallest level of the first piece (a goal's one level)."""
        return float(np.min(self.rhos[0]))

    def record(self) -> dict:
        """Plain JSON for a goal's file: the certifier (``verifier``), levels, periods and stats."""
        return dict(verifier=self.certifier, level=self.level, level_max=float(np.max(self.rhos[0])),
                    periods=self.periods, **asdict(self.stats))


@dataclass
class Branch:
    """A branch to certify: its TVLQR pieces ``sols`` (through their strikes), ending in the set of
    level ``rho_end`` in the last piece's S; for fitted funnels also the ``tree`` it joins, at its
    flat row ``target``."""

    system: System
    sols: list[GridSolution]
    rho_end: float
    rng: np.random.Generator
    options: VerifierOptions = field(default_factory=VerifierOptions)
    stop: StopCondition = NEVER
    tree: object = None
    target: int = -1
    fitted: FittedOptions = field(default_factory=FittedOptions)
