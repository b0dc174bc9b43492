"""Everything a build depends on (:class:`BuildOptions`, with a walker's own :class:`WalkerOptions`),
checked where it is made: an unknown verifier, goal funnel, end or rollout target is a ValueError
naming the choices, never a string that falls through to a default."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import Enum

from ..control.tvlqr import JUMPS
from ..funnels.options import VerifierOptions
from ..funnels.verifiers import get_verifier
from ..trajopt import CollocationOptions


class _Choice(str, Enum):
    """A string option with a fixed set of values (JSON writes its value)."""

    @classmethod
    def of(cls, name: str, value) -> "_Choice":
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"unknown {name} {value!r} (choose from {', '.join(c.value for c in cls)})") from None

    def __str__(self) -> str:
        return self.value


class GoalFunnel(_Choice):
    """A walker's goal funnel: indexed by the cycle's clock (``time``; ``fitted``: the same with its
    basin fitted per block to the gait's rollouts), certified on its post-impact section
    (``sections``), or indexed by phase (``transverse``, docs/transverse.md)."""

    TIME = "time"
    SECTIONS = "sections"
    FITTED = "fitted"
    TRANSVERSE = "transverse"


class GoalEnd(_Choice):
    """Where a walker's branch onto the gait ends: its row a lead ahead, or anywhere near it."""

    POINT = "point"
    PHASE = "phase"


class WalkerRollouts(_Choice):
    """What a walker's branch rollouts must reach (``simulation`` verifier): the parent's funnel
    slice (Reist & Tedrake's test) or the goal (the evaluation's success test)."""

    PARENT = "parent"
    GOAL = "goal"


class BranchFunnel(_Choice):
    """A walker's branch funnel shape: the TVLQR's S scaled (the paper's) or fitted per block of
    rows to the branch's rollouts (:mod:`lqrtree.funnels.fitted`; ``simulation`` verifier)."""

    RICCATI = "riccati"
    FITTED = "fitted"


@dataclass
class WalkerOptions:
    """A walker's (limit-cycle goal's) planning options."""

    #: a branch ends this far [s] ahead (along the tree) of the nearest row, since a walker cannot
    #: stop at the point nearest to it; the leads are tried in turn until one collocation succeeds
    #: (docs/walker.md)
    leads_s: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)
    #: the goal's funnel indexed by the cycle's clock (lqrtree.goal.cycle), certified on the gait's
    #: post-impact section (lqrtree.goal.sections) or indexed by phase (lqrtree.goal.transverse)
    goal_funnel: GoalFunnel = GoalFunnel.TIME
    #: a branch whose nearest row is on the gait ends at the gait's row a lead ahead ("point") or
    #: anywhere on the gait within ``phase_window_s`` of that row ("phase": the end's phase is a
    #: decision variable of the collocation, then snapped to the nearest row and solved again)
    goal_end: GoalEnd = GoalEnd.POINT
    #: half-width of that window [s]
    phase_window_s: float = 0.15
    #: heel strikes a branch may plan through on its way to its end (1 or 2)
    max_strikes: int = 1
    #: with the ``simulation`` verifier: what a branch's rollouts must reach
    rollouts: WalkerRollouts = WalkerRollouts.PARENT
    #: a branch's funnel: the TVLQR's S with the verifier's levels ("riccati"), or forms fitted to
    #: its rollouts and certified by rollouts into the goal ("fitted"; ``simulation`` verifier)
    branch_funnel: BranchFunnel = BranchFunnel.RICCATI

    def __post_init__(self):
        self.goal_funnel = GoalFunnel.of("goal_funnel", self.goal_funnel)
        self.goal_end = GoalEnd.of("goal_end", self.goal_end)
        self.rollouts = WalkerRollouts.of("walker rollouts", self.rollouts)
        self.branch_funnel = BranchFunnel.of("branch funnel", self.branch_funnel)
        self.leads_s = tuple(float(v) for v in self.leads_s)
        if not self.leads_s or min(self.leads_s) <= 0:
            raise ValueError(f"leads_s must be positive seconds, got {self.leads_s!r}")
        if int(self.max_strikes) not in (1, 2):
            raise ValueError(f"max_strikes must be 1 or 2, got {self.max_strikes!r}")
        if not self.phase_window_s > 0:
            raise ValueError(f"phase_window_s must be > 0, got {self.phase_window_s!r}")


@dataclass
class BuildOptions:
    """Everything a build depends on (stored in the tree's metadata and its checkpoint)."""

    verifier: str = "sampling"
    seed: int = 0
    max_iter: int = 500          #: stop after this many consecutive covered-or-failed samples
    max_samples: int = 100_000   #: hard cap on samples drawn
    #: stop (not converged) after this many seconds of wall time; None: no limit
    time_limit_s: float | None = None
    max_nodes: int = 5_000
    workers: int = 1
    collocation: CollocationOptions = field(default_factory=CollocationOptions)
    verifier_options: VerifierOptions = field(default_factory=VerifierOptions)
    jump: str = "saltation"
    substeps: int = 4
    #: False connects covered samples too (dense trees for benchmarks; not Alg. 2)
    skip_covered: bool = True
    #: also skip samples that no funnel holds but that the tree's policy recovers by entry by
    #: simulation (:mod:`lqrtree.policy.entry`: a candidate's model rollout walks into the goal);
    #: they count as covered (report: ``samples_recovered``), so collocation goes where the tree fails
    skip_recovered: bool = False
    #: ``simulation`` verifier on fixed-point systems (walkers: per branch), as Reist & Tedrake
    #: (2010): a new branch's funnel starts large (``sim_rho_init``, ending in its parent's
    #: slice); a sample that a funnel holds is run under the whole tree's policy, counts as
    #: covered when it reaches the goal, and otherwise is excluded from every funnel slice that
    #: held it and connected.  False: each branch is falsified on its own by rollouts into its
    #: parent's slice.
    tree_falsification: bool = True
    #: samples drawn and run under the tree at once (one vectorised rollout); samples later in a
    #: block were run under the tree as it stood when the block was drawn
    falsify_block: int = 64
    #: with two workers or more: W, how far behind the draws the commits may be (extension k is
    #: drawn against the tree holding the results of extensions < k - W, so W + 1 are in flight);
    #: None: 4 (workers - 1).  One worker: always 0 (see :func:`lqrtree.planner.build`)
    window: int | None = None
    #: limit-cycle goals' own options
    walker: WalkerOptions = field(default_factory=WalkerOptions)

    def __post_init__(self):
        get_verifier(self.verifier)          # an unknown name is an error before any work
        if isinstance(self.walker, dict):
            self.walker = WalkerOptions(**self.walker)
        if self.jump not in JUMPS:
            raise ValueError(f"unknown jump {self.jump!r} (choose from {', '.join(JUMPS)})")
        for name in ("max_iter", "max_samples", "max_nodes", "workers", "substeps", "falsify_block"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)!r}")
        if self.walker.branch_funnel == BranchFunnel.FITTED and self.verifier != "simulation":
            raise ValueError("branch_funnel 'fitted' is certified by rollouts: it needs the "
                             f"simulation verifier, not {self.verifier!r}")
        if self.window is not None and int(self.window) < 0:
            raise ValueError(f"window must be >= 0, got {self.window}")

    def to_json(self) -> dict:
        return asdict(self)


def window(opts: BuildOptions) -> int:
    """W, how far behind the draws the commits may be: extension k is drawn once the results of
    extensions < k − W are committed (:func:`lqrtree.planner.build`).  0 with one worker: every
    sample sees every commit before it."""
    if opts.workers <= 1:
        return 0
    return 4 * (opts.workers - 1) if opts.window is None else int(opts.window)


#: the walker's options by the names ``build_options`` and the command line give them
_WALKER_NAMES = {"leads_s": "leads_s", "goal_funnel": "goal_funnel", "goal_end": "goal_end",
                 "phase_window_s": "phase_window_s", "max_strikes": "max_strikes", "walker_rollouts": "rollouts",
                 "branch_funnel": "branch_funnel"}


def build_options(system, verifier: str | None = None, **overrides) -> BuildOptions:
    """``system``'s documented build options (its ``default_verifier``, ``collocation_defaults``,
    ``verifier_defaults`` and ``build_defaults``: plain data on the model, which imports no planner), with
    ``overrides`` (BuildOptions fields, or the walker's by the names of :data:`_WALKER_NAMES`)
    applied; None values leave the default.  A walker's option for a system with a fixed point
    is a ValueError, an unknown name a TypeError."""
    overrides = {k: v for k, v in overrides.items() if v is not None}
    walker = {_WALKER_NAMES[k]: overrides.pop(k) for k in list(overrides) if k in _WALKER_NAMES}
    if walker and not system.hybrid:
        raise ValueError(f"{next(iter(walker))} is for limit-cycle goals; {system.name} has a fixed point")
    known = set(BuildOptions.__dataclass_fields__)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f"unknown build option {unknown[0]!r}")
    base = dict(getattr(system, "build_defaults", {}), verifier=verifier or system.default_verifier,
                collocation=CollocationOptions(**system.collocation_defaults),
                verifier_options=VerifierOptions(**system.verifier_defaults))
    if walker:
        base["walker"] = WalkerOptions(**walker)
    return BuildOptions(**{**base, **overrides})
