"""Controllers along the paper's nominals: LQR at a fixed point and TVLQR along hybrid
trajectories with the jump at impacts (:mod:`.tvlqr`)."""
from .tvlqr import GridSolution, jump_matrix, lqr, tvlqr, tvlqr_segment

__all__ = ["GridSolution", "jump_matrix", "lqr", "tvlqr", "tvlqr_segment"]
