"""The one claim gate: is a pose (a batch alignment, a frame of a batch, a single image) claimed, on its covariance?

Every path states its answer's accuracy and decides its claim from one covariance and one calibration
(:mod:`service.localization.uncertainty`): the estimate's (6, 6) covariance [rotation (rad), translation (m)]
calibrated (``S · cov · S``), plus what the references' own pose errors add (``ref_cov``, same tangent space).

What a claim promises (docs/reference-uncertainty.md): **the pose is determined by the data, relative to the
references, and its stated accuracy is honest**. So the gate makes two tests on two shares of one covariance:

1. **Determined by the data** (the wrong-pose test): the ``1 − gates.max_wrong_probability`` radii of the
   *estimate's own share* (calibrated, the references taken as exact) are within ``gates.wrong_position_m`` /
   ``gates.wrong_rotation_deg``. A pose refused here would be wrong relative to its references whatever they are
   (too few or ill-conditioned matches, a long VIO step). One part of the references' share counts here too
   (``ref_amplified``): what the alignment's geometry makes of the references' errors *beyond* moving with
   them rigidly — an alignment resting on one reference moves exactly as that reference's error moves it, but one
   resting on several whose poses disagree can trade their centimetres into degrees (a near-planar patch:
   bas-relief); then the pose is not determined relative to the references either
   (``pnp.rigid_reference_bound``, ``uncertainty.excess_over``). It is zero for one reference and for a fused
   alignment (``batch.fusion``); the pipeline re-tests it with one capture's correlation measured where it alone
   refuses (``batch.fusion.measured_correlation``).
2. **Useful** (the ceiling): the *stated* 68 % radii (estimate + references: what the answer states) are within
   ``gates.max_stated_position_m`` / ``gates.max_stated_rotation_deg`` — beyond them an answer is no better than
   what a phone's own GPS and compass tell the device, and it is refused with the references' share named.

Under references whose own errors are ~0.5 m / 1° or more, claims are therefore made with stated accuracies
above 0.5 m: precision at (0.5 m, 5°) falls there by construction, and the stated accuracy (covered by the true
error, bench/README.md) is what tells a client how far to trust the pose.

Cause checks (``checks``) are callables ``(decision) -> reason | None`` that refuse a pose for a measured cause the
covariance does not show (e.g. texture-poor views); they run after the uncertainty test, on a pose it accepted, and
the first reason given refuses it (``ClaimDecision.cause`` names the check's reason).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..uncertainty import UncertaintyConfig, accuracy_radii

if TYPE_CHECKING:
    from .config import GateConfig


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
        refused_on_wrong_pose: refused by the wrong-pose test (not determined by the data relative to the
            references), not by the ceiling, a degenerate covariance or a cause check.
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
    refused_on_wrong_pose: bool = False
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
    ref_amplified: np.ndarray | None = None,
) -> ClaimDecision:
    """Decide a claim on ``cov`` (the estimate's (6, 6) covariance [rotation (rad), translation (m)],
    uncalibrated) and ``ref_cov`` (the references' contribution, (6, 6), same tangent space; None: references
    exact): the wrong-pose test on the estimate's share plus ``ref_amplified`` (the part of ``ref_cov`` beyond a
    rigid carry of the references' errors, (6, 6), same tangent space, unscaled; None: zero), the ceiling on the
    stated (total) accuracy (module docstring). ``what`` names the pose in the reason ("alignment", "frame",
    ...); ``shares``: also the estimate's 68 % and the references' radii alone (for diagnostics; the references'
    share is computed anyway when a ceiling refuses, to name it)."""
    pos68, rot68 = accuracy_radii(cov, uncertainty, ref_cov6=ref_cov)
    p_lim = 1.0 - gates.max_wrong_probability
    # the estimate's own share (references exact), with what the geometry amplifies of the references' errors
    lim_m, lim_deg = accuracy_radii(cov, uncertainty, p_lim, ref_cov6=ref_amplified)
    d = ClaimDecision(False, "", pos68, rot68, lim_m, lim_deg)
    if shares:
        d.estimate_position_m68, d.estimate_rotation_deg68 = accuracy_radii(cov, uncertainty)
    if shares and ref_cov is not None:
        d.reference_position_m68, d.reference_rotation_deg68 = accuracy_radii(ref_cov, _UNIT)
    if pos68 is None or rot68 is None or lim_m is None or lim_deg is None:
        d.reason = f"{what} covariance is degenerate"
        return d
    head = (f"{what} too uncertain: P(error > {gates.wrong_position_m} m / {gates.wrong_rotation_deg} deg "
            f"relative to the references) >= {gates.max_wrong_probability}")
    tail = f"(68 % accuracy {pos68:.2f} m / {rot68:.2f} deg)"
    p = 100 * p_lim
    if lim_m > gates.wrong_position_m:
        d.refused_on_wrong_pose = True
        d.reason = f"{head}: {p:.0f} % position radius {lim_m:.2f} m > {gates.wrong_position_m} m {tail}"
        return d
    if lim_deg > gates.wrong_rotation_deg:
        d.refused_on_wrong_pose = True
        d.reason = f"{head}: {p:.0f} % rotation radius {lim_deg:.2f} deg > {gates.wrong_rotation_deg} deg {tail}"
        return d
    if pos68 > gates.max_stated_position_m or rot68 > gates.max_stated_rotation_deg:
        if d.reference_position_m68 is None and ref_cov is not None:
            d.reference_position_m68, d.reference_rotation_deg68 = accuracy_radii(ref_cov, _UNIT)
        share = ("references exact" if d.reference_position_m68 is None else
                 f"the references' own pose errors alone {d.reference_position_m68:.2f} m / "
                 f"{d.reference_rotation_deg68:.2f} deg")
        d.reason = (f"{what} too uncertain to be useful: stated 68 % accuracy {pos68:.2f} m / {rot68:.2f} deg > "
                    f"{gates.max_stated_position_m} m / {gates.max_stated_rotation_deg} deg ({share})")
        return d
    for check in checks:
        why = check(d)
        if why:
            d.reason, d.cause = why, why
            return d
    d.claimed = True
    return d


def claim_batch_frame(
    cov: np.ndarray | None,
    uncertainty: UncertaintyConfig,
    gates: GateConfig,
    ref_cov: np.ndarray | None = None,
    ref_amplified: np.ndarray | None = None,
) -> ClaimDecision:
    """The claim of one frame of a batch whose alignment was claimed: :func:`claim_gate` on the frame's (6, 6)
    camera-frame covariance ``cov`` [rotation (rad), translation (m)] (uncalibrated), with ``ref_cov`` /
    ``ref_amplified`` the references' share and its amplified part in the same tangent space (None: zero).

    A frame without a stated accuracy (``cov`` None or degenerate: ``position_m68`` None) keeps the batch
    alignment's claim (``claimed`` True, no accuracy); one with a stated accuracy is claimed only as the gate
    says (else the caller reports it too uncertain, with that accuracy)."""
    d = claim_gate(cov, uncertainty, gates, ref_cov, "frame", shares=False, ref_amplified=ref_amplified)
    if d.position_m68 is None:
        d.claimed, d.reason = True, ""
    return d


def claim_single_image(
    cov: np.ndarray,
    uncertainty: UncertaintyConfig,
    gates: GateConfig,
    ref_cov: np.ndarray | None,
    epipolar_rotation_deg: float | None = None,
) -> ClaimDecision:
    """The claim of a single image's pose: :func:`claim_gate` on its (6, 6) covariance ``cov`` (right perturbation
    of ``world_from_cam``, [rotation (rad), translation (m)], the single-image path's own factors applied) plus
    ``ref_cov`` (what the references' pose errors carry to it, same tangent space; None: exact).

    ``epipolar_rotation_deg``: the pose's rotation from the one the query-reference epipolar geometry alone gives
    (None: not measured); the pose is refused when it exceeds the gate's ``1 − max_wrong_probability`` rotation
    radius (the structure contradicts the structure-free geometry). A degenerate covariance is refused with
    ``reason`` "pose covariance is degenerate" and no accuracy."""
    checks: list[CauseCheck] = []
    if epipolar_rotation_deg is not None:
        d_epi = epipolar_rotation_deg

        def epipolar_check(d: ClaimDecision) -> str | None:
            if d.rotation_deg_limit is not None and d_epi > d.rotation_deg_limit:
                return (f"structure contradicts the epipolar geometry: rotation {d_epi:.2f} deg from the one "
                        f"the query-reference matches alone give (> {d.rotation_deg_limit:.2f} deg, the "
                        f"{100 * (1 - gates.max_wrong_probability):.0f} % radius)")
            return None

        checks.append(epipolar_check)
    d = claim_gate(cov, uncertainty, gates, ref_cov, "single image", checks=checks)
    if d.position_m68 is None or d.rotation_deg68 is None:
        d.claimed, d.reason = False, "pose covariance is degenerate"
    return d
