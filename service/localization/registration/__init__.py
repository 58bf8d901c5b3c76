"""Reference registration: refine the references' poses of an area from their mutual geometry.

Reference poses are measurements (a provider's SfM, GPS + compass, AR tracking), stated with a 1-sigma per axis
and a capture. Overlapping references see the same scene, so their images measure the references' *relative*
poses far better than the stated poses do; the stated poses (priors) fix what images cannot see: the absolute
frame (position, orientation) and, along a chain, the scale. This package

1. pairs every reference with its nearest neighbours (stated camera centres), matches them with the pipeline's
   feature backend, and estimates each pair's essential matrix (relative rotation, translation direction);
   a pair whose geometry contradicts the stated priors beyond their sigmas, or with too few inliers, is rejected;
2. initialises the poses with a pose graph (priors + pair rotations and directions, robust kernel);
3. solves a bundle adjustment of the poses over the pairs' multi-view points (they give the relative scale along
   a chain; points exist only inside the solve, no map is kept), the stated priors and optional metric
   constraints from localized batches (:class:`BatchConstraint`, the VIO has scale); observations and pairs
   that do not fit are dropped and the problem solved again;
4. states each refined pose's covariance from the registration's own residuals: the keypoint sigma a posteriori;
   the pairs' variance factor (each pair's two-view fit against the registered relative pose, ≥ 1), which
   divides the images' information; and per capture the priors' variance components: the solve's marginal
   treats the stated errors as independent (they average down ~σ/√N), which a capture-common error does not
   do, so the share of the stated variance that the scatter of the stated poses about the registered geometry
   cannot show (its posterior mean, :func:`common_share`) is added as a capture-common term.

Frames and conventions: inputs and outputs are ``cam_from_world`` (OpenCV camera axes). A refined reference's
covariance is (6, 6) over **[rotation vector d in world axes (rad), camera centre in the world (m)]** with
``world_from_cam_true = Exp(d) ∘ world_from_cam`` (rotation) and ``c_true = c + δc`` — the parametrization of
``ReferenceView.orientation_sigma_deg`` / ``position_sigma_m``, carried by ``ReferenceView.pose_covariance``.
Quaternions (provenance only) are [qw, qx, qy, qz]. gtsam is used only through ``adapters.gtsam_graph``.

Modules, by concern (each imports only those above it): ``model`` (config, prior model, batch constraint, pair
geometry, results, frame helpers), ``constraints`` (batch constraints from a localized batch), ``pairs`` (step 1),
``variance`` (the variance factors and components of step 4), ``solve`` (steps 2-3), ``register`` (the entry
points). Import the public names from here.
"""

from __future__ import annotations

from .constraints import (
    batch_constraints_from_correspondences,
    constraints_of_alignment,
)
from .model import (
    BATCH_CONSTRAINT_VERSION,
    REGISTRATION_VERSION,
    BatchConstraint,
    FeaturesFn,
    PairGeometry,
    PriorModel,
    RegisteredReference,
    RegistrationConfig,
    RegistrationResult,
    perturb_pose,
    pose_error_world,
)
from .pairs import (
    select_pairs,
)
from .register import (
    refined_views,
    register_incremental,
    register_references,
)
from .variance import (
    common_share,
)

__all__ = [
    "BATCH_CONSTRAINT_VERSION",
    "BatchConstraint",
    "FeaturesFn",
    "PairGeometry",
    "PriorModel",
    "REGISTRATION_VERSION",
    "RegisteredReference",
    "RegistrationConfig",
    "RegistrationResult",
    "batch_constraints_from_correspondences",
    "common_share",
    "constraints_of_alignment",
    "perturb_pose",
    "pose_error_world",
    "refined_views",
    "register_incremental",
    "register_references",
    "select_pairs",
]
