"""Settings of the mapping back-end, batch (``graph.batch``) and incremental
(``graph.incremental``) alike."""

from __future__ import annotations

from dataclasses import dataclass

from gom_graph.factors.rendering import RenderFactorConfig
from gom_graph.graph.association import AssociationConfig
from gom_graph.graph.objects import ObjectPriorConfig
from gom_graph.graph.observation_factors import ObservationFactorConfig
from gom_graph.graph.reanchor import ReanchorConfig
from gom_graph.graph.step_check import StepCheckConfig


@dataclass(frozen=True)
class BackendConfig:
    """Alternation and graph-solve settings."""

    incremental: bool = False
    """Map the keyframes one at a time with iSAM2 (``graph.incremental``) instead of the batch
    alternation of Levenberg-Marquardt solves (``graph.batch``)."""
    rounds: int = 3
    """Maximum alternation rounds (latent refinement + graph solve); batch mode."""
    refine_iterations: int = 50
    """Latent-refinement iterations per object per round (0 skips refinement)."""
    lm_max_iterations: int = 30
    """Levenberg-Marquardt iterations per graph solve."""
    lm_relative_tol: float = 1e-4
    """LM relative error decrease at which one solve stops."""
    round_relative_tol: float = 1e-3
    """Stop the rounds when the graph error after a solve drops by less than this fraction."""
    round_pose_tol: float = 1e-3
    """... or when no object and no camera moved more than this (metres / radians)."""
    factor: RenderFactorConfig = RenderFactorConfig()
    """How rendering factors are built (their observation model is the mapper's)."""
    observation_factors: ObservationFactorConfig = ObservationFactorConfig()
    """Which observation factors (rendering, point-to-surface) link objects and cameras."""
    odometry_robust_k: float | None = 3.0
    """Huber threshold (Mahalanobis, in sigmas) of the odometry factors; None: Gaussian."""
    refine_accept_tolerance: float | None = 0.1
    """A latent refinement that raises its object's observation error (the graph's objective)
    by more than this fraction is undone, so the alternation does not undo its own steps; the
    slack lets the prior step trade a little data fit for a likelier shape. 0: strictly
    monotone; None: keep every refinement."""
    max_camera_correction: float | None = 1.0
    """A graph solve that moves any camera farther than this (metres) from its initial pose (the
    odometry's, with the step check's corrections) is
    not taken (logged; ``stats.solves_rejected``): on real data with few objects a diverged solve
    flung cameras metres away. None: take every solve."""
    reanchor: ReanchorConfig = ReanchorConfig()
    """Offer objects their cameras' correction after each solve (``graph.reanchor``)."""
    step_check: StepCheckConfig = StepCheckConfig()
    """Odometry steps measured by the objects' depth before association; the steps the objects
    contradict are weakened (``graph.step_check``; batch and incremental mode)."""
    association: AssociationConfig = AssociationConfig()
    """Data association (incremental mode: objects enter the graph when first seen, held by
    weak priors; ``min_frames`` only decides which of them the result keeps)."""
    object_priors: ObjectPriorConfig = ObjectPriorConfig()
    """Weak object priors."""
    gauge_sigma: float = 1e-4
    """Prior on the first camera (fixes the gauge), radians and metres."""
    compute_covariances: bool = True
    """Attach 9x9 marginal covariances to the mapped objects."""
    mesh_resolution: int | None = None
    """Marching-cubes grid of the result's object meshes (0: no meshes); None: the mapper's
    ``mesh_resolution`` (``Refinement.mapper_config``, in a run the ``mapper`` section)."""
    isam_relinearize_threshold: float = 1e-3
    """iSAM2 relinearisation threshold (incremental mode); 0.01 left objects ~3 deg off where
    LM reached ~1 deg."""
    isam_extra_updates: int = 2
    """Extra iSAM2 update() calls after each frame (more nonlinear iterations)."""
    refine_every: int = 0
    """Incremental mode: refine latents of the objects seen every this many frames (0: never)."""
