"""The uncertainty-driven multi-view PnP solver (thesis Eqs. 3.1/3.2) of the C++ extension: one, two or N
cameras, one problem or a batch. Imports without PyTorch."""
from .api import (INITS, LOSSES, WEIGHTINGS, PnPBatchResult, PnPResult, epnp, p3p4, solve_multiview_pnp, solve_pnp,
                  solve_stereo_pnp, solve_stereo_pnp_batch, stereo_rig)

__all__ = ["INITS", "LOSSES", "WEIGHTINGS", "PnPBatchResult", "PnPResult", "epnp", "p3p4", "solve_multiview_pnp",
           "solve_pnp", "solve_stereo_pnp", "solve_stereo_pnp_batch", "stereo_rig"]
