"""GTSAM factors of gom-graph: the rendering residual and the pose / scale / up-axis priors.

Installed as ``gom_graph.factors``.
"""

from gom_graph.factors.priors import (log_scale_prior, odometry_factor, pose_noise, pose_prior,
                                      up_axis_factor, yaw_prior_factor)
from gom_graph.factors.rendering import (FactorBatch, PixelSample, RenderFactorConfig,
                                         ResidualWeights, box_field, ellipsoid_field,
                                         float64_field, rendering_residual, robust_unit_noise,
                                         sample_pixels)

__all__ = [
    "FactorBatch", "PixelSample", "RenderFactorConfig", "ResidualWeights", "box_field",
    "ellipsoid_field", "float64_field", "log_scale_prior", "odometry_factor", "pose_noise",
    "pose_prior", "rendering_residual", "robust_unit_noise", "sample_pixels", "up_axis_factor",
    "yaw_prior_factor",
]
