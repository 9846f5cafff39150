"""RF-visual fusion and localization (§3, §4.1, §4.3), written once against the Array API.

The same functions run under NumPy (the robot runtime) and ``jax.numpy`` (the jitted env): the
namespace comes from the arguments (``rfusion_jax.xp.xp_of``), random draws come in as
arguments, shapes are static and counts are masks. Importing this package never imports JAX.

Per vantage point: ``fuse`` (depth image + one range into the voxel grid) → ``candidates`` →
``cluster_candidates`` (k-means centers C) → ``locate_fused`` (robust trilateration) →
``encode_features`` (the observation) → ``stop_rule``. ``estimate_noise`` reads the ranging
noise from the fit's own residuals (``fusion.stop_sigma=online``, ``env.noise_features``).
"""

from rfusion_jax.fusion.cloud import (
    FusionSpec,
    FusionState,
    allowed_disagreements,
    candidates,
    dense_mask,
    fuse,
    fusion_spec,
    init_fusion,
    observe,
    outlier_tail_prob,
    ring_disagreement,
    voxel_index,
)
from rfusion_jax.fusion.clusters import Clusters, cluster_candidates, kmeans
from rfusion_jax.fusion.features import (
    FEATURE_LAYOUT,
    FEATURE_LAYOUT_VERSION,
    NOISE_FEATURES,
    STOP_FEATURES,
    VISUAL_FEATURES,
    bbox_extent,
    displacement,
    encode_features,
    feature_layout,
    feature_size,
    feature_slices,
    layout_meta,
    layout_version,
    rf_dop,
    rf_only_mask,
    stop_progress,
)
from rfusion_jax.fusion.locate import (
    Estimate,
    candidate_box,
    column_height_range,
    count_distinct,
    fit_sigma,
    locate,
    locate_fused,
    locate_rf,
    predicted_sigma,
    stop_rule,
    workspace_starts,
)
from rfusion_jax.fusion.noise import NoiseEstimate, estimate_noise, noise_constants, noise_feature
from rfusion_jax.fusion.plane import Plane, backproject, fit_plane

__all__ = [
    "FEATURE_LAYOUT",
    "FEATURE_LAYOUT_VERSION",
    "NOISE_FEATURES",
    "NoiseEstimate",
    "STOP_FEATURES",
    "VISUAL_FEATURES",
    "Clusters",
    "Estimate",
    "FusionSpec",
    "FusionState",
    "Plane",
    "allowed_disagreements",
    "backproject",
    "bbox_extent",
    "candidate_box",
    "candidates",
    "cluster_candidates",
    "column_height_range",
    "count_distinct",
    "dense_mask",
    "displacement",
    "encode_features",
    "feature_size",
    "feature_slices",
    "fit_plane",
    "fuse",
    "fusion_spec",
    "init_fusion",
    "kmeans",
    "layout_meta",
    "fit_sigma",
    "locate",
    "predicted_sigma",
    "locate_fused",
    "locate_rf",
    "observe",
    "outlier_tail_prob",
    "rf_dop",
    "rf_only_mask",
    "ring_disagreement",
    "stop_rule",
    "voxel_index",
    "workspace_starts",
    "feature_layout",
    "layout_version",
    "stop_progress",
    "estimate_noise",
    "noise_constants",
    "noise_feature",
]
