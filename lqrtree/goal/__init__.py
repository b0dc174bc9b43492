"""The goal a tree grows towards: one :class:`Goal` type (:mod:`.base`) for a fixed point
(:class:`FixedPointGoal`) and a walker's limit cycle, indexed by its clock
(:class:`CycleGoal`, :mod:`.cycle`; certified on its post-impact section: :class:`SectionGoal`,
:mod:`.sections`) or by its phase (:class:`TransverseGoal`, :mod:`.transverse`);
the gait (:mod:`.gait`), its periodic Riccati and core form (:mod:`.riccati`), and how each goal
is made and certified (:mod:`.certify`)."""
from .base import FixedPointGoal, Goal
from .cycle import CycleGoal
from .sections import SectionGoal
from .transverse import TransverseGoal

__all__ = ["CycleGoal", "FixedPointGoal", "Goal", "SectionGoal", "TransverseGoal"]
