"""The certifiers' options (documented defaults), checked where they are made."""
from __future__ import annotations

from dataclasses import dataclass, field, fields

#: the ``sos`` options' choices
SOS_SATURATION = ("regions", "slab")
SOS_INTERPOLATION = ("exponential", "linear")
SOS_SOLVERS = ("auto", "mosek", "clarabel", "csdp", "scs")


@dataclass
class SosOptions:
    """The ``sos`` verifier's settings (:mod:`lqrtree.funnels.sos`)."""

    taylor_degree: int = 3       #: degree of the Taylor model of the closed loop
    time_stride: int = 4         #: SOS conditions at every this-many-th grid point (and the last)
    multiplier_degree: int = 2   #: degree of the boundary multiplier (branches)
    goal_multiplier_degree: int = 4   #: degree of the multiplier of Vdot (goal; Drake's choice)
    saturation: str = "regions"  #: "regions" (Tedrake 2010 split) or "slab"
    rel_tol: float = 0.02        #: relative precision of each sampled time's level search
    search_steps: int = 10       #: SDPs per sampled time in the level search (at most)
    solver: str = "auto"         #: auto (Mosek if licensed, else Clarabel; CSDP fall-back) or a name
    defect_margin: bool = True   #: bound the nominal's defect between sampled times
    interpolation: str = "exponential"   #: rho between sampled times: "exponential" or "linear"

    def __post_init__(self):
        for name, choices in (("saturation", SOS_SATURATION), ("interpolation", SOS_INTERPOLATION),
                              ("solver", SOS_SOLVERS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"sos {name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}")
        for name in ("taylor_degree", "time_stride", "search_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"sos {name} must be at least 1, got {getattr(self, name)!r}")


@dataclass
class VerifierOptions:
    """Documented defaults of the verifiers."""

    directions: int = 256        #: boundary directions per grid time (sampling verifier)
    bisection_steps: int = 30
    growth: float = 4.0          #: rho(t_k) <= growth * rho(t_k+1): bounds the bisection bracket
    rho_floor: float = 1e-6      #: funnels whose start level is below this are rejected
    sim_samples: int = 200       #: rollouts per round (simulation verifier)
    sim_rounds: int = 30
    sim_rho_init: float = 1e3    #: the large initial funnel level (simulation verifier)
    shrink: float = 0.99         #: a failed rollout's states are excluded with this factor
    goal_radii: int = 60         #: radii scanned per direction for the goal region of attraction
    goal_rho_max: float = 1e3
    goal_horizon_s: float = 5.0  #: rollout length for the goal (simulation verifier)
    impact_window: float = 0.1   #: fraction of a piece simulated on each side of an impact
    impact_samples: int = 200    #: states per start time of the impact check
    #: bisection steps in log c of a pre-impact piece's end level (hybrid_rho): 7 narrow a bracket
    #: of ~1e6 to ~11 % of the level, at half the impact checks of 14 (docs/walker.md)
    level_bisection_steps: int = 7
    sos: SosOptions = field(default_factory=SosOptions)

    def __post_init__(self):
        if isinstance(self.sos, dict):
            self.sos = SosOptions(**self.sos)
        if not 0 < self.shrink < 1:
            raise ValueError(f"shrink must lie in (0, 1), got {self.shrink!r}")
        if not 0 < self.impact_window < 1:
            raise ValueError(f"impact_window must lie in (0, 1), got {self.impact_window!r}")

    @classmethod
    def from_json(cls, d: dict) -> "VerifierOptions":
        """The options of :func:`dataclasses.asdict` (unknown names: ValueError)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown verifier option(s) {', '.join(unknown)}")
        return cls(**d)


@dataclass
class FittedOptions:
    """The blocks and the test states of fitted funnels (:mod:`lqrtree.funnels.fitted`)."""

    #: blocks of rows per piece, each with its own form (K >= 4 per step: the issue's sections)
    blocks: int = 4
    #: blocks of the gait's rows for its fitted basin (:func:`lqrtree.funnels.fitted.fitted_basin`),
    #: and their reach
    #: (64: 0.041 of 1000 region states in the basin against 0.032 with 32, 0.039 with 96 and
    #: 0.042 with 128 for 1.8 times 64's time; docs/walker.md)
    goal_blocks: int = 64
    goal_radius: float = 2.5
    #: training states per block, at radii in [r_min, radius] (region units; :func:`_ball`)
    train: int = 144
    #: fresh states per block and round that must all pass
    confirm: int = 48
    #: then, once a block passes, fresh states that must all pass for its certificate (a third
    #: inside, the rest on its boundary); a failure sends the block back to the rounds
    certify: int = 144
    #: refits with the counterexamples found, then shrinks of the block's radius by ``shrink``
    rounds: int = 4
    shrinks: int = 6
    shrink: float = 1.3
    #: the largest half-axis of a block's ellipsoid [region units], and the training draws' reach
    radius: float = 1.5
    r_min: float = 0.02
    #: a counterexample y found by a test excludes y / margin from the next fit (a failure's
    #: neighbourhood fails too; the fit alone would put its boundary just past y)
    margin: float = 1.4
    #: the tests' passing states join the next fit's training states (they pull its boundary out)
    keep_passing: bool = True
