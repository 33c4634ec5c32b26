"""GTSAM factors of gom-graph: the rendering and point-to-surface residuals and the pose / scale /
up-axis priors.

Installed as ``gom_graph.factors``.
"""

from gom_graph.factors.points import (PointFactorBatch, PointFactorConfig, PointSample,
                                      point_factor, point_residual, sample_points)
from gom_graph.factors.priors import (log_scale_prior, odometry_factor, pose_noise, pose_prior,
                                      up_axis_factor, yaw_prior_factor)
from gom_graph.factors.rendering import (FactorBatch, PixelSample, RenderFactorConfig,
                                         float64_field, object_samples, rendering_residual,
                                         robust_unit_noise, sample_pixels, weigh_samples)

__all__ = [
    "PointFactorBatch", "PointFactorConfig", "PointSample", "point_factor", "point_residual",
    "sample_points",
    "FactorBatch", "PixelSample", "RenderFactorConfig", "object_samples", "weigh_samples",
    "float64_field", "log_scale_prior", "odometry_factor", "pose_noise",
    "pose_prior", "rendering_residual", "robust_unit_noise", "sample_pixels", "up_axis_factor",
    "yaw_prior_factor",
]
