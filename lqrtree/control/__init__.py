"""Controllers along the paper's nominals: LQR at a fixed point, TVLQR along hybrid trajectories
with the jump at impacts (:mod:`.tvlqr`), and the transverse (phase-indexed) periodic Riccati
around a hybrid limit cycle (:mod:`.transverse`)."""
from .tvlqr import GridSolution, jump_matrix, lqr, tvlqr, tvlqr_segment

__all__ = ["GridSolution", "jump_matrix", "lqr", "tvlqr", "tvlqr_segment"]
