"""The collocation's options and result (documented defaults)."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..trajectory import Trajectory


class Timeout(RuntimeError):
    """Raised inside a solver's callback to end the solve (out of time, or the build's stop)."""


@dataclass
class CollocationOptions:
    """Settings of one collocation solve (documented defaults)."""

    knots: int = 21                    #: knots per segment
    duration_bounds: tuple[float, float] = (0.2, 4.0)  #: bounds of each segment's duration [s]
    time_weight: float = 1.0           #: cost = integral u'Ru dt + time_weight * duration
    timeout_s: float = 40.0            #: wall-clock limit of one solve (the paper's 40 s)
    solver: str = "snopt"              #: "snopt" or "ipopt"
    #: after the first solver's tries fail (or it is missing, or raised), try the other once
    fallback: bool = True
    #: IPOPT's iteration limit (its successes in pendulum trees took under 100; its failures ran
    #: up to the limit, 3000 before, 8 s each)
    ipopt_iterations: int = 200
    #: further tries from another initial guess after a local infeasibility
    retries: int = 1
    major_iterations: int = 300
    #: SNOPT's "Hessian updates": above 75 variables SNOPT keeps a limited-memory Hessian of 10
    #: updates by default; with 40 the 41-knot swing-up took 102 evaluations instead of 293
    #: (benchmarks/components.py); for smaller problems (full-memory Hessian) it resets it
    hessian_updates: int = 40
    tolerance: float = 1e-6
    #: SNOPT's major optimality tolerance (relative)
    optimality_tolerance: float = 1e-4
    #: random initial inputs are drawn in this fraction of the input range (1: the paper's guess;
    #: for strong actuators full-range noise makes the first iterate so infeasible that the
    #: solver gives up, so such systems document a smaller scale)
    guess_input_scale: float = 1.0
    #: optional (low, high) bounds on every knot's state (e.g. keep a walker's legs below horizontal)
    state_bounds: tuple | None = None
    #: after a failed connection, the planner tries the same start once more per wrapped angle
    #: and direction with that angle shifted by +-2 pi (the same physical state, planned the other
    #: way round the circle: a straight-line guess through the other side)
    alternative_windings: bool = False
    #: replace the solution by the closed-loop rollout of the true dynamics under its TVLQR before
    #: the funnel is verified (the interpolant's defects between knots, which the verifier sees as
    #: a drift of the nominal, are gone); the planner shrinks the end level by the end-point miss
    closed_loop_nominal: bool = False
    #: an impact must be approached from the guard's positive side, the guard falling at least this
    #: fast there [guard units / s]: the hybrid simulator (and a real foot) strikes only on a
    #: downward crossing; without it 5 of 90 pre-impact pieces of a 96-node walker tree planned
    #: their strike where the swing foot rose out of the ground, and states in their funnels
    #: struck ~50 ms late and fell.  (The gait strikes at about -4.6; those pieces at +0.2..+1.5.)
    strike_rate_min: float = 0.1
    #: at every planned strike the state is this far inside the guard's active side
    #: (``System.guard_active_normal``: a walker's swing leg in front, by this many rad); without
    #: it a quarter of the trajectories collocated into the walker's gait "struck" with the swing
    #: leg behind, which the simulator (and Drake) never do, and their rollouts fell
    strike_clearance: float = 0.05

    def __post_init__(self):
        if self.solver not in ("snopt", "ipopt"):
            raise ValueError(f"unknown collocation solver {self.solver!r} (choose from snopt, ipopt)")
        if int(self.knots) < 2:
            raise ValueError(f"knots must be at least 2, got {self.knots!r}")
        lo, hi = self.duration_bounds
        if not 0 < lo <= hi:
            raise ValueError(f"duration_bounds must be 0 < low <= high, got {self.duration_bounds!r}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s!r}")


@dataclass
class CollocationResult:
    success: bool
    trajectory: Trajectory | None
    cost: float = float("nan")
    solver: str = ""
    status: str = ""
    wall_time_s: float = 0.0
    info: dict = field(default_factory=dict)
