"""The plug-in modules. Importing this module fills the registries of ``gom_graph.registry``:
datasets ("synthetic", "tum", "scannet"), shape priors ("bundled", "shap-e") and shape models
("bundled") from the modules listed here; pose sources ("kiss-icp", "open3d-rgbd", "trajectory",
"host-drift", "ground-truth", "given") from ``gom_graph.odometry.config``; mask sources ("auto",
"dataset", "folder", "geometric") from ``gom_graph.masks.config``. None of them imports an
optional dependency (diffusers, ray) at import time."""

from gom_graph.data import scannet, synthetic, tum  # noqa: F401
from gom_graph.masks import config as mask_config  # noqa: F401
from gom_graph.odometry import config as odometry_config  # noqa: F401
from gom_graph.prior import bundled, shap_e  # noqa: F401
from gom_graph.shape import model as shape_model  # noqa: F401
