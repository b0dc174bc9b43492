"""Everything a build depends on (:class:`BuildOptions`, with a walker's own :class:`WalkerOptions`),
checked where it is made: an unknown verifier or funnel shape, or a combination that cannot be
built (fitted funnels without the simulation verifier or on a fixed point), is a ValueError naming
the choices, never a string that falls through to a default."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from enum import Enum

from ..control.tvlqr import JUMPS
from ..funnels.options import FittedOptions, VerifierOptions
from ..funnels.verifiers import get_verifier
from ..policy.entry import EntryOptions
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


class Funnels(_Choice):
    """A tree's funnel shapes.  ``riccati`` (the paper's): every piece's funnel is its TVLQR's S
    scaled by the verifier's level, the walker's goal funnel by the cycle's clock.  ``fitted``
    (walkers, the ``simulation`` verifier; the walker's default): the gait's basin and every
    branch's funnels fitted per block of rows to their controllers' rollouts and certified by
    rollouts into the goal's certified sets (:mod:`lqrtree.funnels.fitted`, docs/walker.md)."""

    RICCATI = "riccati"
    FITTED = "fitted"


@dataclass
class WalkerOptions:
    """A walker's (limit-cycle goal's) planning options."""

    #: a branch ends this far [s] ahead (along the tree) of the nearest row, since a walker cannot
    #: stop at the point nearest to it; the leads are tried in turn until one collocation succeeds
    #: (docs/walker.md)
    leads_s: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)
    #: the blocks, training and test states of fitted funnels (``funnels="fitted"``)
    fitted: FittedOptions = field(default_factory=FittedOptions)

    def __post_init__(self):
        if isinstance(self.fitted, dict):
            self.fitted = FittedOptions(**self.fitted)
        self.leads_s = tuple(float(v) for v in self.leads_s)
        if not self.leads_s or min(self.leads_s) <= 0:
            raise ValueError(f"leads_s must be positive seconds, got {self.leads_s!r}")


@dataclass
class BuildOptions:
    """Everything a build depends on (stored in the tree's metadata and its checkpoint)."""

    verifier: str = "sampling"
    #: the funnels' shapes (:class:`Funnels`)
    funnels: Funnels = Funnels.RICCATI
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
    #: how a state that no funnel holds chooses its chain by simulation (the policy's entry; the
    #: build asks it with ``skip_recovered``): the system's ``entry_defaults``
    entry: EntryOptions = field(default_factory=EntryOptions)

    def __post_init__(self):
        get_verifier(self.verifier)          # an unknown name is an error before any work
        self.funnels = Funnels.of("funnels", self.funnels)
        if isinstance(self.walker, dict):
            self.walker = WalkerOptions(**self.walker)
        if isinstance(self.entry, dict):
            self.entry = EntryOptions.from_json(self.entry)
        if self.jump not in JUMPS:
            raise ValueError(f"unknown jump {self.jump!r} (choose from {', '.join(JUMPS)})")
        for name in ("max_iter", "max_samples", "max_nodes", "workers", "substeps", "falsify_block"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)!r}")
        if self.funnels == Funnels.FITTED and self.verifier != "simulation":
            raise ValueError("fitted funnels are certified by rollouts: they need the simulation "
                             f"verifier, not {self.verifier!r} (or choose funnels 'riccati')")
        if self.window is not None and int(self.window) < 0:
            raise ValueError(f"window must be >= 0, got {self.window}")

    def check(self, system) -> None:
        """The options that ``system`` cannot use are a ValueError (nothing falls through)."""
        check_funnels(system, self.funnels)

    def to_json(self) -> dict:
        """Plain JSON types (as a tree file and report.json read back)."""
        return json.loads(json.dumps(dict(asdict(self), funnels=self.funnels.value)))


def check_funnels(system, funnels) -> None:
    """Fitted funnels on a system with a fixed point are a ValueError."""
    if Funnels.of("funnels", funnels) == Funnels.FITTED and not system.hybrid:
        raise ValueError(f"fitted funnels are for limit-cycle goals; {system.name} has a fixed "
                         "point (choose funnels 'riccati')")


def window(opts: BuildOptions) -> int:
    """W, how far behind the draws the commits may be: extension k is drawn once the results of
    extensions < k − W are committed (:func:`lqrtree.planner.build`).  0 with one worker: every
    sample sees every commit before it."""
    if opts.workers <= 1:
        return 0
    return 4 * (opts.workers - 1) if opts.window is None else int(opts.window)


#: the walker's options by the names ``build_options`` gives them
_WALKER_NAMES = ("leads_s",)


def default_funnels(system, verifier: str) -> Funnels:
    """``system``'s funnels under ``verifier``: its ``default_funnels`` where the verifier can
    certify them (fitted funnels need the ``simulation`` verifier), else the paper's."""
    funnels = Funnels.of("funnels", getattr(system, "default_funnels", "riccati"))
    return funnels if funnels != Funnels.FITTED or verifier == "simulation" else Funnels.RICCATI


def build_options(system, verifier: str | None = None, funnels: str | None = None,
                  **overrides) -> BuildOptions:
    """``system``'s documented build options (its ``default_verifier``, ``default_funnels``,
    ``collocation_defaults``, ``verifier_defaults``, ``entry_defaults`` and ``build_defaults``:
    plain data on the model, which imports no planner), with ``overrides`` (BuildOptions fields,
    or the walker's ``leads_s``) applied; None values leave the default.  ``funnels`` None: the
    system's where ``verifier`` certifies them (:func:`default_funnels`).  An option that
    ``system`` cannot use is a ValueError, an unknown name a TypeError."""
    overrides = {k: v for k, v in overrides.items() if v is not None}
    walker = {k: overrides.pop(k) for k in list(overrides) if k in _WALKER_NAMES}
    if walker and not system.hybrid:
        raise ValueError(f"{next(iter(walker))} is for limit-cycle goals; {system.name} has a fixed point")
    known = set(BuildOptions.__dataclass_fields__)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f"unknown build option {unknown[0]!r}")
    verifier = verifier or system.default_verifier
    if funnels is not None:              # before the verifier's check: the system's words first
        check_funnels(system, funnels)
    base = dict(getattr(system, "build_defaults", {}), verifier=verifier,
                funnels=funnels or default_funnels(system, verifier),
                collocation=CollocationOptions(**system.collocation_defaults),
                verifier_options=VerifierOptions(**system.verifier_defaults),
                entry=EntryOptions(**system.entry_defaults))
    if walker:
        base["walker"] = WalkerOptions(**walker)
    opts = BuildOptions(**{**base, **overrides})
    opts.check(system)
    return opts
