"""The goal a tree grows towards: one :class:`Goal` type (:mod:`.base`) for a fixed point
(:class:`FixedPointGoal`) and a walker's limit cycle indexed by its clock (:class:`CycleGoal`,
:mod:`.cycle`); the gait (:mod:`.gait`), its periodic Riccati and core form (:mod:`.riccati`),
and how each goal is made and certified (:mod:`.certify`)."""
from .base import FixedPointGoal, Goal
from .cycle import CycleGoal

__all__ = ["CycleGoal", "FixedPointGoal", "Goal"]
