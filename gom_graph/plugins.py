"""The plug-in modules. Importing this module fills the registries of ``gom_graph.registry``:
datasets ("synthetic", "tum", "scannet"), pose sources ("kiss-icp", "open3d-rgbd",
"trajectory", "host-drift", "ground-truth", "given") and shape priors ("bundled", "shap-e"). None of them imports an
optional dependency (diffusers, ray) at import time."""

from gom_graph.data import scannet, synthetic, tum  # noqa: F401
from gom_graph.graph import frontend, host_odometry  # noqa: F401
from gom_graph.prior import bundled, shap_e  # noqa: F401
