"""What a build reports and what it saves to resume: how an extension ended (:class:`Outcome`,
:class:`Extension`), report.json (:class:`BuildReport`), and the checkpoint's state
(:class:`BuildState`)."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields
from enum import Enum

import numpy as np
from scipy.stats import beta

from .. import __version__
from ..control import GridSolution


class Outcome(str, Enum):
    """How an extension ended; report.json's ``failure_reasons`` counts the failures by value."""

    ADDED = "added"
    OUTSIDE = "target outside the verified tree"
    COLLOCATION = "collocation failed"
    VERIFICATION = "verification failed"
    EMPTY = "verified funnel is empty at the sample"


@dataclass
class Extension:
    """Result of one attempt to connect a sample to the tree."""

    success: bool
    outcome: "Outcome"
    sols: list[GridSolution] | None = None
    rhos: list[np.ndarray] | None = None
    parent_row: int = -1
    timings: dict = field(default_factory=lambda: {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0})
    detail: str = ""         #: the solver's or verifier's own words, where it gave some
    #: the pieces' fitted funnel forms (:mod:`lqrtree.funnels.fitted`); None: the TVLQR's S
    forms: list[np.ndarray] | None = None

    @property
    def reason(self) -> str:
        return f"{self.outcome.value} ({self.detail})" if self.detail else self.outcome.value


#: SPEC §3's branch_rate window: the build's last MAXITER (500) samples
BRANCH_WINDOW = 500


@dataclass
class BuildReport:
    system: str
    verifier: str
    seed: int
    samples: int = 0
    nodes: int = 1
    converged: bool = False
    interrupted: bool = False
    wall_time_s: float = 0.0
    time_breakdown_s: dict = field(default_factory=lambda: {"trajopt": 0.0, "tvlqr": 0.0, "verify": 0.0, "other": 0.0})
    samples_inside: int = 0
    samples_recovered: int = 0
    samples_failed: int = 0
    #: samples held by a funnel whose rollout under the tree missed the goal (simulation verifier)
    samples_falsified: int = 0
    failure_reasons: dict = field(default_factory=dict)
    #: the longest run of consecutive covered-or-failed samples (MAXITER of them converge)
    longest_streak: int = 0
    #: the samples counted when each branch was added: how fast samples still add branches
    nodes_added_at: list = field(default_factory=list)
    version: str = __version__
    #: the funnels' shapes (``riccati`` or ``fitted``) and every option the build used
    funnels: str = "riccati"
    #: the branches' certificate in words (:func:`lqrtree.planner.branch.certificate`)
    certificate: str = ""
    build_options: dict = field(default_factory=dict)

    def branch_rate(self, window: int = BRANCH_WINDOW, max_iter: int | None = None) -> dict:
        """SPEC §3's ``branch_rate``: the share of the last ``window`` samples (all, where fewer)
        that added a branch, with its one-sided 95 % Clopper-Pearson upper bound; and
        ``samples_to_converge``: the expected samples until ``max_iter`` (the build's MAXITER)
        consecutive ones add none, were every sample to add a branch at that rate independently,
        (1 - q^N) / (p q^N) with q = 1 - p (None where it exceeds 1e15, the rule out of reach)."""
        w = min(int(window), self.samples)
        k = sum(1 for s in self.nodes_added_at if s > self.samples - w)
        upper = 1.0 if w == 0 or k == w else float(beta.ppf(0.95, k + 1, w - k))
        p = k / w if w else 0.0
        n = int(self.build_options.get("max_iter", BRANCH_WINDOW) if max_iter is None else max_iter)
        to_go = None
        if w and p == 0.0:
            to_go = 0.0
        elif p < 1.0 and n * -np.log1p(-p) < np.log(1e15 * p):
            qn = (1.0 - p) ** n
            to_go = float((1.0 - qn) / (p * qn))
        return {"window": w, "rate": p, "upper_95": upper, "samples_to_converge": to_go}

    def to_json(self) -> dict:
        return dict(asdict(self), branch_rate=self.branch_rate())


@dataclass
class BuildState:
    """What a build needs besides its tree to go on exactly where it stopped, taken at a commit
    (see :func:`build`): the sampler's random state, the run of consecutive covered-or-failed
    samples, the report's counters and (tree falsification) the drawn samples not yet used, all
    as they were before the first draw not committed; and, per draw beyond the last commit (in
    flight when the state was taken), what a resume needs to make it again as it was first made:
    how many pieces the tree had then, and the streak's bound then.  A resumed build makes those
    draws again from the saved random state, so it draws the same samples with the same seeds
    against the same trees as one that never stopped.  JSON-able: it is written beside tree.npz
    with every checkpoint; the tree written with it holds no effect of the draws beyond its
    commit (their exclusions are taken back)."""

    rng_state: dict
    streak: int
    report: dict
    queue: list = field(default_factory=list)    #: [x, held, reached] per drawn sample
    replay: list = field(default_factory=list)   #: [pieces, bound] per draw beyond the last commit

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "BuildState":
        return cls(d["rng_state"], int(d["streak"]), dict(d["report"]), list(d.get("queue", [])),
                   [[int(n), int(b)] for n, b in d.get("replay", [])])


def report_from(d: dict) -> BuildReport:
    names = {f.name for f in fields(BuildReport)}
    rep = BuildReport(**{k: v for k, v in d.items() if k in names})
    rep.converged = rep.interrupted = False
    return rep


def finish(rep: BuildReport, t_start: float) -> None:
    rep.wall_time_s = time.perf_counter() - t_start
    tb = rep.time_breakdown_s
    tb["other"] = max(0.0, rep.wall_time_s - tb["trajopt"] - tb["tvlqr"] - tb["verify"])
