"""Levenberg-Marquardt over the batch bundle adjustment's parameter blocks (poses and points).

Each iteration assembles the IRLS-weighted normal equations at the current state
(:meth:`~service.localization.batch.blocks.BlockLayout.assemble`) and tries damped steps, the damping raised ten
times after each rejected one (at most 8 tries), lowered ten times after an accepted one; it stops when no step
lowers the robust cost, the relative decrease falls below 1e-6 or the pose step below 1e-9.
"""

from __future__ import annotations

import numpy as np

from .blocks import BlockLayout, NormalEquations, apply_step
from .residuals import BatchResiduals, State


def levenberg_marquardt(
    res: BatchResiduals, layout: BlockLayout, st: State, max_iterations: int
) -> tuple[State, float, int, NormalEquations | None]:
    """Refine the state ``st`` (poses and points) of the problem ``res``.

    Args:
        res: the problem's residuals.
        layout: its block layout.
        st: the initial state.
        max_iterations: LM iteration cap.

    Returns:
        The final state, its robust cost, the iterations run, and the normal equations of the last iteration
        (assembled at the state that iteration started from; None when no iteration ran), for the covariance.
    """
    cost = res.total_cost(st)
    lam = 1e-3
    it = 0
    ne = None
    for it in range(1, max_iterations + 1):  # noqa: B007 (reported below)
        ne = layout.assemble(st)
        Hpp_diag = np.maximum(np.diagonal(ne.Hpp, axis1=1, axis2=2), 1e-9)[:, None, :]
        H_cc_diag = np.diag(np.maximum(np.diag(ne.H_cc), 1e-9))
        improved = False
        dc = np.zeros(6 * res.F)
        for _ in range(8):
            step = layout.damped_step(ne, lam, Hpp_diag, H_cc_diag)
            if step is None:
                lam *= 10
                continue
            dc, dx = step
            st_new = res.evaluate(*apply_step(st, dc, dx))
            c1 = res.total_cost(st_new)
            if c1 < cost:
                rel = (cost - c1) / max(cost, 1e-12)
                st, cost = st_new, c1
                lam = max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or rel < 1e-6 or np.linalg.norm(dc) < 1e-9:
            break
    return st, cost, it, ne
