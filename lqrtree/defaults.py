"""The build options a system is documented to use: its collocation and verifier settings
(plain data on the model: ``default_verifier``, ``collocation_defaults``, ``verifier_defaults``)
turned into the planner's options.  Beside the planner, so that models import no planner."""
from __future__ import annotations

from .planner import BuildOptions
from .systems.base import System
from .trajopt import CollocationOptions
from .verification import VerifierOptions


#: planner settings a system's builds use unless told otherwise (BuildOptions fields), by system
#: name, with the reason measured in docs/walker.md
PLANNER_DEFAULTS: dict[str, dict] = {
    # (free-phase ends, --goal-end phase, added 9 branches instead of 7 from the 40 region states
    # of evaluate --seed 0 against the gait alone, but a 600 s tree with them evaluated 0.207
    # against 0.221 with point ends: docs/walker.md; so the walker keeps the plain defaults)
    "compass-gait": {},
}


def build_options(system: System, verifier: str | None = None, **overrides) -> BuildOptions:
    """``system``'s documented build options, with ``overrides`` (BuildOptions fields) applied;
    None values leave the default."""
    opts = BuildOptions(verifier=verifier or system.default_verifier,
                        collocation=CollocationOptions(**system.collocation_defaults),
                        verifier_options=VerifierOptions(**system.verifier_defaults))
    overrides = {**PLANNER_DEFAULTS.get(system.name, {}),
                 **{k: v for k, v in overrides.items() if v is not None}}
    for k, v in overrides.items():
        if not hasattr(opts, k):
            raise TypeError(f"unknown build option {k!r}")
        setattr(opts, k, v)
    return opts
