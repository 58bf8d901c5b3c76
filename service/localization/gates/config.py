"""The claim gates' configuration: when a batch alignment and a frame are trusted (``PipelineConfig.gates``)."""

from __future__ import annotations

from pydantic import Field

from ..config import StageConfig


class GateConfig(StageConfig):
    """When is a batch alignment trusted (honest failures: a wrong pose is worse than none).

    Attributes:
        min_batch_inliers: inliers of the batch alignment.
        min_inlier_ratio: inliers / correspondences of the batch alignment (chance consensus on garbage is low).
        min_supporting_frames: frames contributing at least ``min_frame_support`` inliers (a pooled estimate
            carried by a single frame's points is only accepted if that frame alone passes ``pnp.min_inliers``).
        min_frame_support: see above.
        wrong_position_m: a pose farther than this from the truth *relative to its references* counts as wrong
            (the precision definition, on exact references).
        wrong_rotation_deg: same for the rotation angle.
        max_wrong_probability: the batch alignment (its uncertainty evaluated at the batch's middle camera) and
            then every frame (its own marginal from the refinement) are claimed only when, under the calibrated
            uncertainty model of :mod:`service.localization.uncertainty`, the probability that the *estimate's
            own* error (the references taken as exact) exceeds ``wrong_position_m`` / ``wrong_rotation_deg`` is
            below this; e.g. a frame placed through a long, noisy VIO step far from any support is reported
            ``too_uncertain``.
        max_stated_position_m: the usefulness ceiling on the *stated* 68 % position radius (estimate plus the
            references' own pose errors): 5 m, what a phone's GPS tells the device on its own (3-5 m horizontal
            at 68 % in the open, more in streets; the vertical ~1.5x). A visual fix that states less accuracy
            than that adds nothing the device does not have, and is refused naming the references' share.
        max_stated_rotation_deg: same for the orientation: 10°, a phone's compass heading (5-15° at 68 %, worse
            near steel and cars; the tilt from its accelerometer is better than a degree).

    The references' own pose errors (stated per reference, else ``uncertainty.default_reference_*``) enter the
    stated accuracy that every gate's ceiling evaluates; the wrong-pose test is on the estimate's share alone
    (:mod:`service.localization.gates.claim`: a claim says the pose is determined by the data relative to the
    references, and that its stated accuracy is honest).
    """

    min_batch_inliers: int = Field(25, ge=4)
    min_inlier_ratio: float = Field(0.15, ge=0, le=1)
    min_supporting_frames: int = Field(2, ge=1)
    min_frame_support: int = Field(8, ge=1)
    wrong_position_m: float = Field(0.5, gt=0)
    wrong_rotation_deg: float = Field(5.0, gt=0)
    max_wrong_probability: float = Field(0.01, gt=0, lt=0.5)
    max_stated_position_m: float = Field(5.0, gt=0)
    max_stated_rotation_deg: float = Field(10.0, gt=0)
