"""The tree's policy over many closed loops (the evaluation's rollouts): the tracking law
(:class:`~lqrtree.closedloop.tracking.Tracker`) with re-look-ups after a push and, for states that
no funnel holds, entry by simulation where the system documents it (:mod:`lqrtree.policy.entry`)."""
from __future__ import annotations

from ..closedloop.tracking import Tracker
from .entry import EntryBySimulation, EntryOptions


def entry_default(sys, relookup: bool = True, root_only: bool = False, entry: bool | None = None) -> bool:
    """Whether a policy's states in no funnel choose theirs by simulation (:mod:`lqrtree.policy.entry`):
    ``entry`` if given, else the system's ``outside_fallback == "simulation"``, and then only for
    policies that re-look-up (the verifiers' own test rollouts never do) and not the goal alone."""
    if entry is not None:
        return bool(entry)
    return relookup and not root_only and sys.outside_fallback == "simulation"


def entry_options(tree) -> EntryOptions:
    """The entry settings the tree was built with (its build options record them), else its
    system's ``entry_defaults``."""
    recorded = tree.meta.get("build_options", {}).get("entry")     # checked by lqrtree.treefile
    if recorded:
        return EntryOptions.from_json(recorded)
    return EntryOptions(**tree.system.entry_defaults)


class BatchPolicy(Tracker):
    """The tree's policy over B closed loops (``root_only``: the goal's controller alone;
    ``relookup``: loops pushed out of their funnel look again; ``entry``: as
    :func:`entry_default`)."""

    def __init__(self, tree, root_only: bool = False, relookup: bool = True,
                 relookup_margin: float | None = None, entry: bool | None = None):
        #: states that no funnel holds choose their funnel by rollouts on the model
        self.entry = entry_default(tree.system, relookup, root_only, entry)
        chooser = EntryBySimulation(entry_options(tree)) if self.entry else None
        super().__init__(tree, root_only=root_only, relookup=relookup, relookup_margin=relookup_margin,
                         chooser=chooser)
        self.tree = tree

    @property
    def entry_options(self) -> EntryOptions | None:
        return None if self.chooser is None else self.chooser.options
