"""gom-graph: object-level mapping back-end for SLAM with a 3D diffusion shape prior."""

__version__ = "0.1.0"
