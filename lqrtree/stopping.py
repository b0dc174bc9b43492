"""When a build's solves must end: a value passed down to every solve, as OMPL passes a
``PlannerTerminationCondition`` to ``solve``.

A :class:`StopCondition` holds an absolute wall-clock deadline (``time.time()``, so a copy sent to
a worker process or a Ray task on another machine of a clock-synchronised cluster means the same
instant) and, in the process that made it, an interrupt flag (the first Ctrl-C).  The flag is a
``threading.Event`` and cannot cross processes: a pickled copy keeps the deadline only, and the
parent stops waiting for (and ends) its workers when it is interrupted.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field


class Stopped(Exception):
    """Raised inside a solve that its stop condition ended (a build out of time or interrupted)."""


@dataclass(frozen=True)
class StopCondition:
    deadline: float = math.inf                       #: time.time() at which every solve ends
    interrupt: threading.Event | None = field(default=None, compare=False, repr=False)

    @classmethod
    def after(cls, seconds: float | None, interruptible: bool = True) -> "StopCondition":
        """Ends ``seconds`` from now (never when None); with a fresh interrupt flag."""
        deadline = math.inf if seconds is None else time.time() + seconds
        return cls(deadline, threading.Event() if interruptible else None)

    @property
    def interrupted(self) -> bool:
        return self.interrupt is not None and self.interrupt.is_set()

    def __call__(self) -> bool:
        """True once the deadline has passed or the build was interrupted."""
        return self.interrupted or time.time() > self.deadline

    def check(self) -> None:
        """Raise :class:`Stopped` when the condition holds (for loops inside a solve)."""
        if self():
            raise Stopped("stopped (the build's time is up or it was interrupted)")

    def __getstate__(self):
        return {"deadline": self.deadline, "interrupt": None}


#: never stops: the default of every solve called outside a build
NEVER = StopCondition()
