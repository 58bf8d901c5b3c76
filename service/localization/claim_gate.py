"""The one claim gate: is a pose (a batch alignment, a frame of a batch, a single image) claimed, on its covariance?

Every path states its answer's accuracy and decides its claim from one covariance and one calibration
(:mod:`service.localization.uncertainty`): the estimate's (6, 6) covariance [rotation (rad), translation (m)]
calibrated, plus what the references' own pose errors add (``ref_cov``, same tangent space). The pose is claimed
only when its ``1 − gates.max_wrong_probability`` radii are within ``gates.wrong_position_m`` /
``gates.wrong_rotation_deg`` (the precision definition) — and every cause check passes.

Cause checks (``checks``) are callables ``(decision) -> reason | None`` that refuse a pose for a measured cause the
covariance does not show (e.g. texture-poor views); they run after the uncertainty test, on a pose it accepted, and
the first reason given refuses it (``ClaimDecision.cause`` names the check's reason).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .uncertainty import UncertaintyConfig, accuracy_radii

if TYPE_CHECKING:
    from .pipeline_config import GateConfig


@dataclass
class ClaimDecision:
    """The claim gate's answer.

    Attributes:
        claimed: the pose may be claimed.
        reason: why not ("" when claimed).
        position_m68 / rotation_deg68: the stated accuracy (68 % radii, m / deg; None: degenerate covariance).
        position_m_limit / rotation_deg_limit: the ``1 − max_wrong_probability`` radii the gate compared.
        reference_position_m68 / reference_rotation_deg68: the references' share alone (68 % radii; None when
            no reference term was given).
        estimate_position_m68 / estimate_rotation_deg68: the estimate's share alone (calibrated 68 % radii, the
            references taken as exact).
        cause: the reason of the cause check that refused the pose (None: none did).
    """

    claimed: bool
    reason: str
    position_m68: float | None = None
    rotation_deg68: float | None = None
    position_m_limit: float | None = None
    rotation_deg_limit: float | None = None
    reference_position_m68: float | None = None
    reference_rotation_deg68: float | None = None
    estimate_position_m68: float | None = None
    estimate_rotation_deg68: float | None = None
    cause: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        """The numbers for diagnostics (the keys the batch gate has always reported)."""
        out: dict[str, Any] = {}
        for k in ("position_m68", "rotation_deg68", "position_m_limit", "rotation_deg_limit",
                  "reference_position_m68", "reference_rotation_deg68", "estimate_position_m68",
                  "estimate_rotation_deg68"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        if self.cause is not None:
            out["cause"] = self.cause
        return out


CauseCheck = Callable[[ClaimDecision], "str | None"]

_UNIT = UncertaintyConfig(position_scale=1.0, rotation_scale=1.0)


def claim_gate(
    cov: np.ndarray | None,
    uncertainty: UncertaintyConfig,
    gates: GateConfig,
    ref_cov: np.ndarray | None = None,
    what: str = "pose",
    checks: Sequence[CauseCheck] = (),
    shares: bool = True,
) -> ClaimDecision:
    """Decide a claim on ``cov`` (the estimate's (6, 6) covariance, uncalibrated) and ``ref_cov`` (the
    references' contribution, (6, 6), same tangent space; None: references exact). ``what`` names the pose in the
    reason ("alignment", "frame", ...); ``shares``: also the estimate's and the references' radii alone (for
    diagnostics; four more radii, ~3 ms)."""
    pos68, rot68 = accuracy_radii(cov, uncertainty, ref_cov6=ref_cov)
    p_lim = 1.0 - gates.max_wrong_probability
    lim_m, lim_deg = accuracy_radii(cov, uncertainty, p_lim, ref_cov6=ref_cov)
    d = ClaimDecision(False, "", pos68, rot68, lim_m, lim_deg)
    if shares:
        d.estimate_position_m68, d.estimate_rotation_deg68 = accuracy_radii(cov, uncertainty)
    if shares and ref_cov is not None:
        d.reference_position_m68, d.reference_rotation_deg68 = accuracy_radii(ref_cov, _UNIT)
    if pos68 is None or rot68 is None or lim_m is None or lim_deg is None:
        d.reason = f"{what} covariance is degenerate"
        return d
    head = (f"{what} too uncertain: P(error > {gates.wrong_position_m} m / {gates.wrong_rotation_deg} deg) >= "
            f"{gates.max_wrong_probability}")
    tail = f"(68 % accuracy {pos68:.2f} m / {rot68:.2f} deg)"
    p = 100 * p_lim
    if lim_m > gates.wrong_position_m:
        d.reason = f"{head}: {p:.0f} % position radius {lim_m:.2f} m > {gates.wrong_position_m} m {tail}"
        return d
    if lim_deg > gates.wrong_rotation_deg:
        d.reason = f"{head}: {p:.0f} % rotation radius {lim_deg:.2f} deg > {gates.wrong_rotation_deg} deg {tail}"
        return d
    for check in checks:
        why = check(d)
        if why:
            d.reason, d.cause = why, why
            return d
    d.claimed = True
    return d
