"""Direct collocation (Hermite-Simpson) point to point, through impacts, and periodic
(:mod:`.collocation`), its defects with their exact sparse Jacobian (:mod:`.defects`) and its
options (:mod:`.options`)."""
from .collocation import collocate
from .defects import autodiff_constraint
from .options import CollocationOptions, CollocationResult

__all__ = ["CollocationOptions", "CollocationResult", "autodiff_constraint", "collocate"]
