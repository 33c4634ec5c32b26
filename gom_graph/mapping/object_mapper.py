"""Per-object mapping: one object, a few RGB-D views with known cameras -> 9-DoF pose + shape.

The GOM refinement (paper Sec. 3.3): starting from an ICP pose and the prompt's mean latent,
alternate observation steps (Adam on the latent and the pose, through differentiable volume
rendering and a point-to-surface term) with diffusion-prior steps on the latent. Baselines and
ablations are modes of the same loop (``gom_graph.mapping.modes``). See docs/mapping.md.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch
from torch.func import functional_call

from gom_graph.errors import InputError
from gom_graph.geometry import so3_exp_t, world_to_object_rays_t
from gom_graph.mapping import losses
from gom_graph.mapping.hypotheses import HypothesisConfig, candidate_poses, score_hypotheses
from gom_graph.mapping.initialisation import (LATENT_INITS, PoseHypothesis, PoseInitConfig,
                                              hidden_axes, initialise_pose,
                                              latent_surface_points, typical_aspect,
                                              typical_half_extents)
from gom_graph.mapping.modes import Mode, get_mode
from gom_graph.mapping.observations import (ObjectObservation, ObservationBatch,
                                            ObservationConfig, prepare_observations, sample_rays)
from gom_graph.mapping.prior_weighting import annealed_t_range, coverage_weights
from gom_graph.results import MappedObject
from gom_graph.mapping.state import ObjectState
from gom_graph.observation_model import (ObservationModel, metric_conversion, sdf_normals,
                                         term_weights)
from gom_graph.prior.base import Condition, ShapePrior
from gom_graph.prior.sizes import SizeDistribution
from gom_graph.shape.detail import (DetailConfig, DetailField, detail_regulariser, object_code,
                                    split_detail, zero_detail)
from gom_graph.shape.frames import box_to_frame, canonical_box, mesh_box
from gom_graph.shape.renderer import RenderConfig, RenderOutput, render_rays
from gom_graph.types import ObjectPose
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)

Observations = Sequence[ObjectObservation] | ObservationBatch


SIZE_AXES = ("all", "hidden")
"""Values of ``MapperConfig.size_prior_axes``."""


@dataclass
class MapperConfig:
    """Settings of the per-object mapper (defaults: see docs/mapping.md)."""

    iterations: int = 200
    """Observation iterations J of a refinement (the paper's 200)."""
    lr: float = 0.05
    """Adam step size of the normalised latent (unit variance per value)."""
    translation_lr: float = 0.005
    """Adam step size of the translation, metres."""
    rotation_lr: float = 0.01
    """Adam step size of the rotation vector, radians."""
    scale_lr: float = 0.01
    """Adam step size of the log half-extents."""
    lr_final_fraction: float = 1.0
    """The observation steps' step sizes (latent, detail grids, pose) fall along a half cosine
    from their values above to this fraction of them over each refinement (1 keeps them
    constant). Small late steps leave less of the last ray batches' sampling noise in the
    field and the pose."""
    upright: bool = True
    """Optimise yaw only (z-up world, upright objects): roll and pitch stay as initialised."""
    prior_every: int = 2
    """A prior step after every ``prior_every``-th observation step."""
    prior_lr: float = 0.03
    """Prior step size lambda in ``z <- z - lambda * Delta`` for a prompt the prior knows (a
    category, or any prompt of a prior without categories)."""
    prior_lr_unconditional: float = 0.03
    """The step size when the prompt gives the prior nothing to condition on (no embedding and no
    category: "an object", or a noun the bundled prior matches to none of its categories). The
    unconditional prior is a mixture of the training categories, so its pull on an object of none
    of them is a bias toward furniture, not knowledge of the object: keep it weak when
    ``prior_lr`` is raised."""
    prior_t_range: tuple[int, int] = (200, 800)
    """Diffusion steps t of the prior gradient are drawn from U[lo, hi)."""
    prior_k: int = 4
    """Noise draws averaged per prior step."""
    prior_t_anneal: float = 0.5
    """In [0, 1): 0 draws t from the whole ``prior_t_range`` at every step; otherwise from a
    window ``(1 - prior_t_anneal)`` of the range wide that slides from its top to its bottom
    over a refinement (``prior_weighting.annealed_t_range``)."""
    prior_gradient_weight: float = 0.0
    """0: the prior step is its own plain step ``z <- z - prior_lr * Delta``. Above 0: the
    prior's Delta, times this weight, is added to the latent's gradient in the observation
    steps instead (the latest Delta until the next prior iteration), so Adam moves the latent
    by the sum: per latent value, whichever of the observations and the prior has the larger
    say sets the direction, and values the observations do not reach follow the prior."""
    prior_observed_weight: float = 1.0
    """Prior step weight on latent cells that the observed surface points cover well (cells
    nothing observed keep weight 1; ``prior_weighting.coverage_weights``). 1 = uniform."""
    size_prior_weight: float = 0.0
    """Weight of the prior's size term in the observation steps of modes with a prior step:
    the negative log-likelihood of the log half-extents under the prompt's category size
    distribution (``ShapePrior.size_distribution``; nothing for a prompt without a category).
    0 = off."""
    size_prior_axes: str = "all"
    """Axes the size term acts on: "all", or "hidden": only the horizontal box axes whose
    extent the views do not see in full at the start of the refinement
    (``initialisation.hidden_axes``; the observations pin the others)."""
    aspect_weight: float = 1.0
    """With a shape model whose canonical frame keeps proportions (``shape.frames``,
    "proportional"), the weight of ``sum_i (log s_i - mean(log s))^2`` on the pose's scale in
    every observation step: the scale is pulled towards one size on all axes, so the object's
    proportions are left to the latent, where the prior judges them. Ignored by per-axis shape
    models (their scale *is* the proportions)."""
    size_prior_everywhere: bool = False
    """Apply the size term in every mode that optimises the pose, with or without a prior
    step (an ablation: what the size statistics alone give the no-prior baseline)."""
    rays_per_iteration: int = 256
    """Rays per observation step, in total over all views (so the cost does not grow with
    the number of views)."""
    mask_fraction: float = ObservationModel.mask_fraction
    """Share of the rays drawn from mask pixels; the rest come from the free-space band."""
    points_per_iteration: int = 256
    """Observed surface points per observation step for the point-to-surface term."""
    band_pixels: int = ObservationModel.band_pixels
    """Width (pixels) of the band around each mask whose rays should miss the object."""
    render: RenderConfig = field(default_factory=lambda: RenderConfig(n_samples=32))
    """Volume rendering (samples per ray, opacity sharpness)."""
    stratified_samples: bool = False
    """Observation steps place each ray's samples at random depths within their evenly
    spaced bins (drawn afresh each step) instead of at fixed depths, so the field is
    constrained between the fixed sample depths too."""
    depth_weight: float = ObservationModel.depth_weight
    """Weight of the depth term."""
    colour_weight: float = ObservationModel.colour_weight
    """Weight of the colour term."""
    silhouette_weight: float = ObservationModel.silhouette_weight
    """Weight of the silhouette term (opacity vs mask / band)."""
    miss_weight: float = ObservationModel.miss_weight
    """Weight of the term pulling mask rays that miss the surface onto it."""
    points_weight: float = ObservationModel.points_weight
    """Weight of the point-to-surface term."""
    depth_sigma: float = ObservationModel.depth_sigma
    """Expected depth error (metres): depth residuals are divided by it."""
    colour_sigma: float = ObservationModel.colour_sigma
    """Expected colour error (0..1): colour residuals are divided by it."""
    point_sigma: float = ObservationModel.point_sigma
    """Expected point-to-surface distance (metres)."""
    point_normal_metric: bool = ObservationModel.point_normal_metric
    """Point term in metres along the field's normal at each point (``1 / |n / s|``, the
    observation model's ``metric_conversion``) instead of the geometric mean half-extent."""
    noise_reference_depth: float = ObservationModel.noise_reference_depth
    """0: the two noise levels above hold at every depth; above 0 (metres) both grow as
    ``(z / noise_reference_depth)^2`` beyond that observed depth (``ObservationModel``)."""
    huber_delta: float = ObservationModel.huber_delta
    """Huber threshold, in sigmas, of the depth, colour and point terms."""
    n_yaw_hypotheses: int = 4
    """Yaw hypotheses of the ICP initialisation."""
    init_latent: str = "mean"
    """Starting latent: "mean" (the prompt's mean latent) or "gaussian" (z ~ N(0, I))."""
    seed: int = 0
    """Seed of ray / point / noise sampling: a refinement is deterministic."""
    mesh_resolution: int = 64
    """Marching-cubes resolution of the output mesh."""
    hypotheses: HypothesisConfig = field(default_factory=HypothesisConfig)
    """Posterior scoring of several ICP pose hypotheses (``gom_graph.mapping.hypotheses``)."""
    icp: PoseInitConfig = field(default_factory=PoseInitConfig)
    """The ICP initialisation (``n_yaw_hypotheses`` above overrides its own)."""
    observations: ObservationConfig = field(default_factory=ObservationConfig)
    """Ray / point pools (``band_pixels`` above overrides its own)."""
    detail: DetailConfig = field(default_factory=DetailConfig)
    """Per-object sdf and colour residual grids over the decoded field (see
    docs/shape_model.md); the ``scratch`` mode fits them whatever ``detail.enabled`` says."""

    def observation_model(self) -> ObservationModel:
        """The shared observation model of these settings (the graph's factors use it too)."""
        return ObservationModel(
            depth_sigma=self.depth_sigma, colour_sigma=self.colour_sigma,
            point_sigma=self.point_sigma, huber_delta=self.huber_delta,
            point_normal_metric=self.point_normal_metric,
            noise_reference_depth=self.noise_reference_depth,
            depth_weight=self.depth_weight, colour_weight=self.colour_weight,
            silhouette_weight=self.silhouette_weight, miss_weight=self.miss_weight,
            points_weight=self.points_weight, band_pixels=self.band_pixels,
            occluder_margin=self.observations.occluder_margin, mask_fraction=self.mask_fraction)

    def __post_init__(self) -> None:
        if self.init_latent not in LATENT_INITS:
            raise InputError(f"init_latent must be one of {sorted(LATENT_INITS)}, "
                             f"got '{self.init_latent}'")
        lo, hi = self.prior_t_range
        if not 0 <= lo < hi:
            raise InputError(f"prior_t_range must satisfy 0 <= lo < hi, got {self.prior_t_range}")
        if not (self.size_prior_weight >= 0.0 and math.isfinite(self.size_prior_weight)):
            raise InputError(f"size_prior_weight must be finite and >= 0, got "
                             f"{self.size_prior_weight}")
        if self.size_prior_axes not in SIZE_AXES:
            raise InputError(f"size_prior_axes must be one of {SIZE_AXES}, got "
                             f"'{self.size_prior_axes}'")
        if not 0.0 <= self.prior_t_anneal < 1.0:
            raise InputError(f"prior_t_anneal must be in [0, 1), got {self.prior_t_anneal}")
        if not (self.prior_gradient_weight >= 0.0 and math.isfinite(self.prior_gradient_weight)):
            raise InputError("prior_gradient_weight must be finite and >= 0, "
                             f"got {self.prior_gradient_weight}")
        if not 0.0 <= self.prior_observed_weight <= 1.0:
            raise InputError("prior_observed_weight must be in [0, 1], "
                             f"got {self.prior_observed_weight}")
        if not 0.0 < self.lr_final_fraction <= 1.0:
            raise InputError(f"lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}")
        if not (self.aspect_weight >= 0.0 and math.isfinite(self.aspect_weight)):
            raise InputError(f"aspect_weight must be finite and >= 0, got {self.aspect_weight}")
        if self.rays_per_iteration < 1 or self.iterations < 0:
            raise InputError("rays_per_iteration must be >= 1 and iterations >= 0")


def step_size_factor(final_fraction: float, progress: float) -> float:
    """Multiplier of the observation steps' step sizes at ``progress`` (0 at the first step of
    a refinement, 1 at its last): a half cosine from 1 down to ``final_fraction``."""
    return final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress))


def prior_step_size(config: MapperConfig, cond: Condition) -> float:
    """``config.prior_lr``, or ``config.prior_lr_unconditional`` for a prompt that conditions
    the prior on nothing (no embedding and no category)."""
    if cond.embedding is None and cond.category is None:
        return config.prior_lr_unconditional
    return config.prior_lr


@dataclass(frozen=True)
class ColourError:
    """Held-out colour error of a mapped object, split by whether the map covers each ray."""

    COVERED_OPACITY = 0.5
    """A mask ray whose rendered opacity is at least this is covered by the map."""

    mean: float
    """Mean absolute RGB error (0..1) over the mask rays (``ObjectMapper.colour_error``)."""
    miss_share: float
    """Share of the mask rays the map does not cover: a shape or pose error, not a colour one."""
    from_misses: float
    """The part of ``mean`` the uncovered rays make (their error summed, over all rays)."""
    on_hits: float
    """Mean error over the covered rays (NaN when none): the colour where the shape is."""


class ObjectMapper:
    """Maps one object at a time; holds no per-object state between calls."""

    def __init__(self, prior: ShapePrior, config: MapperConfig | None = None,
                 sink: Sink | None = None) -> None:
        config = config if config is not None else MapperConfig()
        self.prior = prior
        self.config = config
        self.sink = sink if sink is not None else NullSink()
        self._icp_config = replace(config.icp, n_yaw_hypotheses=config.n_yaw_hypotheses)
        self._obs_config = replace(config.observations, band_pixels=config.band_pixels)
        self.model = config.observation_model()
        """The shared observation model of these settings (the graph's factors use it too)."""
        # The decoder is shared and frozen: call it on detached weights so no gradient is
        # accumulated into it.
        self.shape = prior.shape_model
        """The prior's shape model: decoder, latent layout, normalisation."""
        decoder = self.shape.decoder
        self._decoder_weights = {**{k: v.detach() for k, v in decoder.named_parameters()},
                                 **dict(decoder.named_buffers())}
        weights = self._decoder_weights
        self.code_field = DetailField(
            lambda latent, points: functional_call(decoder, weights, (latent, points)),
            self.shape.latent_spec.shape, config.detail.spec)
        """The combined field ``(object code, points) -> (sdf, rgb)`` (``shape.detail``)."""
        self._sphere_field = DetailField(None, self.shape.latent_spec.shape, config.detail.spec)
        """The same for codes on the sphere base, without evaluating the decoder."""

    # ------------------------------------------------------------------ public API
    def prepare(self, observations: Observations) -> ObservationBatch:
        """Ray / point pools of the observations (pass the result to ``refine`` repeatedly to
        skip the preparation)."""
        if isinstance(observations, ObservationBatch):
            return observations
        return prepare_observations(observations, self._obs_config)

    def initialise(self, observations: Observations, prompt: str,
                   latent_init: str | None = None, template: str = "mean",
                   mode: str = "joint") -> ObjectState:
        """ICP pose against a template shape, and the starting latent.

        ``latent_init`` defaults to ``config.init_latent``; ``template`` is "mean" (align the
        prompt's mean shape, the default) or "initial" (align the starting latent's shape).
        With ``config.hypotheses`` asking for more than one candidate, the best ICP hypotheses
        are refined briefly in ``mode`` and scored by the posterior
        (``gom_graph.mapping.hypotheses``); the winner's refined state is returned."""
        batch = self.prepare(observations)
        z0 = self._initial_latent(prompt, latent_init or self.config.init_latent)
        template_z = z0 if template == "initial" else self.prior.mean_latent(prompt)
        hyp = self.config.hypotheses
        poses = [h.pose for h in self.pose_hypotheses(batch, prompt, template_z)]
        candidates = candidate_poses(poses, batch.camera_centres, hyp)
        if len(candidates) == 1:
            return ObjectState.from_pose(candidates[0], z0)
        return score_hypotheses(self, batch, prompt, mode, candidates, z0, hyp)[0].state

    def initial_pose(self, observations: Observations, prompt: str,
                     template_z: torch.Tensor) -> ObjectPose:
        """The best ICP pose of the shape of ``template_z`` (normalised latent)."""
        return self.pose_hypotheses(observations, prompt, template_z)[0].pose

    def pose_hypotheses(self, observations: Observations, prompt: str,
                        template_z: torch.Tensor) -> list[PoseHypothesis]:
        """ICP's yaw hypotheses for the shape of ``template_z``, best ICP score first."""
        batch = self.prepare(observations)
        latent = self.shape.denormalise(template_z.to(torch.float32))
        points_obj, normals_obj = latent_surface_points(
            self.shape.decoder, latent, self._icp_config.template_points,
            self._icp_config.template_resolution, seed=self.config.seed)
        typical = typical_half_extents(self.prior, prompt, self._icp_config)
        aspect = typical_aspect(self.prior, prompt, self._icp_config)
        proportional = self.shape.canonical_frame == "proportional"
        if proportional:
            # ICP fits boxes to a template that fills [-1, 1]^3; the template's own box then
            # maps each fitted box back to a pose of the proportion-keeping frame.
            centre, half = canonical_box(points_obj)
            points_obj = (points_obj - centre) / half
            normals_obj = normals_obj * half
            normals_obj /= np.linalg.norm(normals_obj, axis=1, keepdims=True).clip(1e-12)
        _, hypotheses = initialise_pose(batch, points_obj, normals_obj, aspect,
                                        self._icp_config, typical)
        if proportional:
            for h in hypotheses:
                h.pose = box_to_frame(h.pose, centre, half)
        best = hypotheses[0]
        log.debug("ICP init: yaw %.2f fitness %.2f rmse %.3f violation %.2f (of %d)",
                  best.yaw, best.fitness, best.rmse, best.violation, len(hypotheses))
        return hypotheses

    def refine(self, state: ObjectState, observations: Observations, prompt: str,
               iterations: int | None = None, optimise_pose: bool = True, mode: str = "joint",
               object_id: int = 0, start_iteration: int = 0) -> tuple[ObjectState, list[float]]:
        """Run a mode's schedule from ``state``; returns the new state and the total
        observation loss of each observation step (before the step).

        ``optimise_pose=False`` keeps the pose fixed (between factor-graph solves)."""
        mode_spec = get_mode(mode)
        batch = self.prepare(observations)
        iterations = self.config.iterations if iterations is None else int(iterations)
        cond = self.prior.encode_prompt(prompt)
        generator = torch.Generator().manual_seed(self.config.seed + start_iteration)
        state = self.with_detail(state.detached(), mode_spec.base)
        optimiser = self._optimiser(state, mode_spec, optimise_pose)
        points = torch.as_tensor(batch.points_world, dtype=torch.float32)
        size = self.size_term(mode_spec, prompt, state, batch) if optimise_pose else None
        history: list[float] = []
        plan = mode_spec.schedule.plan(iterations, self.config.prior_every)
        base_lrs = [] if optimiser is None else [g["lr"] for g in optimiser.param_groups]
        prior_grad = None
        for i, step in enumerate(plan):
            iteration = start_iteration + i
            if step.observe and optimiser is not None:
                self._gate_detail(state, mode_spec, (i + 0.5) / len(plan))
                factor = step_size_factor(self.config.lr_final_fraction, i / max(len(plan) - 1, 1))
                for group, lr in zip(optimiser.param_groups, base_lrs):
                    group["lr"] = lr * factor
                history.append(self._observation_step(state, batch, points, optimiser,
                                                      generator, object_id, iteration, size,
                                                      prior_grad))
            if step.prior and mode_spec.prior_step is not None:
                prior_grad = self._prior_step(state, mode_spec, cond, generator, object_id,
                                              iteration, points, (i + 0.5) / len(plan),
                                              apply=not (step.observe and
                                                         self._prior_in_optimiser(state, optimiser)))
        return state.detached(), history

    def map_object(self, observations: Observations, prompt: str, mode: str = "joint",
                   object_id: int = 0, category: str | None = None,
                   init_pose: ObjectPose | None = None, optimise_pose: bool = True) -> MappedObject:
        """Initialise (unless ``init_pose`` is given), refine with the mode's schedule and
        extract the world-frame mesh. ``optimise_pose=False`` keeps the initial pose (e.g. a
        ground-truth pose, to measure shape reconstruction alone)."""
        mode_spec = get_mode(mode)
        batch = self.prepare(observations)
        latent_init = mode_spec.latent_init or self.config.init_latent
        if init_pose is None:
            state = self.initialise(batch, prompt, latent_init, mode_spec.icp_template, mode)
        else:
            state = ObjectState.from_pose(init_pose, self._initial_latent(prompt, latent_init))
        iterations = round(mode_spec.iteration_scale * self.config.iterations)
        state, history = self.refine(state, batch, prompt, iterations,
                                     optimise_pose and mode_spec.optimise_pose, mode,
                                     object_id=object_id)
        if not state.is_finite():
            raise InputError(f"object {object_id}: refinement diverged (non-finite state)")
        cond = self.prior.encode_prompt(prompt)
        latent = self.shape.denormalise(state.z).detach()
        pose = state.pose()
        detail = state.detail()
        mesh_world = self._world_mesh(latent, pose, detail, state.base)
        box = None
        if self.shape.canonical_frame == "proportional" and mesh_world is not None:
            box = mesh_box(mesh_world, pose)
        mapped = MappedObject(
            object_id=object_id, category=category or cond.category or "object", prompt=prompt,
            pose=pose, latent=latent, mesh_world=mesh_world,
            loss_history=history, observed_frames=list(batch.frame_indices),
            detail=detail, base=state.base, box=box)
        self.sink.log_object(mapped)
        return mapped

    def colour_error(self, mapped: MappedObject, observations: Observations,
                     max_rays: int = 2048) -> float:
        """Mean absolute RGB error (0..1) of the object's rendered colour against the observed
        colour on the mask pixels of ``observations`` (views not used for fitting, to score
        the colour field); a ray that misses the object renders black and counts as error."""
        return self.colour_errors(mapped, observations, max_rays).mean

    @torch.no_grad()
    def colour_errors(self, mapped: MappedObject, observations: Observations,
                      max_rays: int = 2048) -> "ColourError":
        """``colour_error`` split by whether the map covers each mask ray (``ColourError``)."""
        batch = self.prepare(observations)
        idx = batch.mask_indices
        if len(idx) == 0:
            raise InputError("colour_error needs observations with mask pixels")
        if len(idx) > max_rays:
            generator = torch.Generator().manual_seed(self.config.seed)
            idx = idx[torch.randperm(len(idx), generator=generator)[:max_rays]]
        state = self.state_of(mapped)
        rays_o, rays_d = world_to_object_rays_t(batch.rays_o[idx], batch.rays_d[idx],
                                                so3_exp_t(state.rotvec), state.t,
                                                torch.exp(state.log_scale))
        render = render_rays(self.state_field(state), rays_o, rays_d, self.config.render)
        error = (render.colour - batch.colour[idx]).abs().mean(dim=1)
        covered = render.opacity >= ColourError.COVERED_OPACITY
        return ColourError(
            mean=float(error.mean()), miss_share=float((~covered).float().mean()),
            from_misses=float(error[~covered].sum() / len(error)),
            on_hits=float(error[covered].mean()) if bool(covered.any()) else float("nan"))

    # ------------------------------------------------------------------ steps
    def field(self, z: torch.Tensor):
        """The decoded neural field of normalised latent ``z`` alone (no detail grids):
        canonical points -> (sdf, rgb)."""
        latent = self.shape.denormalise(z)
        decoder, weights = self.shape.decoder, self._decoder_weights
        return lambda points: functional_call(decoder, weights, (latent, points))

    def state_field(self, state: ObjectState):
        """The object's combined field (base + detail grids): canonical points -> (sdf, rgb).
        A state without grids reads the decoded field alone."""
        detail = state.detail()
        if detail is None and state.base == "decoder":
            return self.field(state.z)
        detail = zero_detail(self.config.detail.spec) if detail is None else detail
        code = object_code(self.shape.denormalise(state.z), detail, state.base)
        field = self._sphere_field if state.base == "sphere" else self.code_field
        return lambda points: field(code, points)

    def with_detail(self, state: ObjectState, base: str = "decoder") -> ObjectState:
        """The state with zero detail grids where it has none, on ``base``."""
        sdf, rgb = state.detail_sdf, state.detail_rgb
        if sdf is None or rgb is None:
            sdf, rgb = (g.reshape(-1) for g in split_detail(zero_detail(self.config.detail.spec),
                                                             self.config.detail.spec))
        return replace(state, detail_sdf=sdf.clone(), detail_rgb=rgb.clone(), base=base)

    def state_of(self, mapped: MappedObject) -> ObjectState:
        """The state of a mapped object (pose, normalised latent, detail grids, base)."""
        state = ObjectState.from_pose(mapped.pose, self.shape.normalise(mapped.latent))
        if mapped.detail is None:
            return replace(state, base=mapped.base)
        sdf, rgb = split_detail(mapped.detail.to(torch.float32), self.config.detail.spec)
        return replace(state, detail_sdf=sdf.reshape(-1).clone(), detail_rgb=rgb.reshape(-1).clone(),
                       base=mapped.base)

    def fits_detail(self, mode: Mode) -> bool:
        """Observation steps of ``mode`` move the detail grids."""
        return mode.shape_from_observations and (self.config.detail.enabled or mode.base != "decoder")

    def _gate_detail(self, state: ObjectState, mode: Mode, progress: float) -> None:
        """Hold the detail grids (no gradient, so Adam skips them) until ``progress`` (share
        of the refinement done) reaches ``detail.start_fraction``."""
        if state.detail_sdf is None or state.detail_rgb is None or not self.fits_detail(mode):
            return
        start = 0.0 if mode.base != "decoder" else self.config.detail.start_fraction
        for grid in (state.detail_sdf, state.detail_rgb):
            grid.requires_grad_(progress >= start)

    def detail_penalty(self, state: ObjectState) -> torch.Tensor:
        """Decay + smoothness of the state's detail grids (0 without grids)."""
        detail = state.detail()
        if detail is None:
            return torch.zeros(())
        return detail_regulariser(detail, self.config.detail.spec, self.config.detail.regulariser)

    def observation_losses(self, state: ObjectState, batch: ObservationBatch,
                           points_world: torch.Tensor,
                           generator: torch.Generator) -> dict[str, torch.Tensor]:
        """Unweighted loss terms of one random batch of rays and points."""
        cfg, model = self.config, self.model
        idx = sample_rays(batch, cfg.rays_per_iteration, cfg.mask_fraction, generator)
        targets = losses.RayTargets(batch.depth[idx], batch.depth_valid[idx], batch.colour[idx],
                                    batch.in_mask[idx], batch.silhouette_valid[idx])
        R = so3_exp_t(state.rotvec)
        scale = torch.exp(state.log_scale)
        rays_o, rays_d = world_to_object_rays_t(batch.rays_o[idx], batch.rays_d[idx], R,
                                                state.t, scale)
        field = self.state_field(state)
        offsets = (torch.rand((len(idx), cfg.render.n_samples), generator=generator,
                              dtype=rays_o.dtype) if cfg.stratified_samples else None)
        render: RenderOutput = render_rays(field, rays_o, rays_d, cfg.render, offsets)
        pick = torch.randint(len(points_world), (cfg.points_per_iteration,), generator=generator)
        points_obj = ((points_world[pick] - state.t) @ R) / scale
        sdf_points, _ = field(points_obj)
        points_depth = (torch.as_tensor(batch.points_depth, dtype=sdf_points.dtype)[pick]
                        if model.noise_reference_depth > 0.0 else None)
        metric = (metric_conversion(sdf_normals(lambda p: field(p)[0], points_obj), scale)
                  if model.point_normal_metric else torch.exp(state.log_scale.mean()).detach())
        return {
            "depth": losses.depth_loss(render, targets, model),
            "colour": losses.colour_loss(render, targets, model),
            "silhouette": losses.silhouette_loss(render, targets, model),
            "miss": losses.miss_loss(render, targets, cfg.render.sharpness),
            "points": losses.point_loss(sdf_points, metric, model, points_depth),
        }

    def size_term(self, mode: Mode, prompt: str, state: ObjectState | None = None,
                  batch: ObservationBatch | None = None
                  ) -> tuple[SizeDistribution, torch.Tensor] | None:
        """The size distribution the observation steps of ``mode`` weigh the log half-extents
        with and the weight of each axis, or None (weight 0, a mode without a prior step, a
        prompt without a known category, or no hidden axis to act on). The "hidden" axes are
        judged from ``state``'s box and ``batch``'s cameras."""
        cfg = self.config
        if cfg.size_prior_weight <= 0.0 or not (mode.prior_step is not None
                                                or cfg.size_prior_everywhere):
            return None
        size = self.prior.size_distribution(prompt)
        if size is None:
            return None
        axes = torch.ones(3)
        if cfg.size_prior_axes == "hidden":
            if state is None or batch is None:
                raise InputError('size_prior_axes "hidden" needs the state and observations')
            axes = torch.as_tensor(hidden_axes(state.pose(), batch.camera_centres,
                                               self._icp_config), dtype=torch.float32)
            if not bool(axes.any()):
                return None
        return size, axes

    def total_loss(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        weights = term_weights(self.model)
        return sum(weights[name] * value for name, value in terms.items())

    def _optimiser(self, state: ObjectState, mode: Mode,
                   optimise_pose: bool) -> torch.optim.Optimizer | None:
        cfg = self.config
        groups = []
        if mode.shape_from_observations and mode.base == "decoder":
            groups.append({"params": [state.z], "lr": cfg.lr})
        if self.fits_detail(mode):
            groups += [{"params": [state.detail_sdf], "lr": cfg.detail.sdf_lr},
                       {"params": [state.detail_rgb], "lr": cfg.detail.colour_lr}]
        if optimise_pose:
            groups += [{"params": [state.t], "lr": cfg.translation_lr},
                       {"params": [state.rotvec], "lr": cfg.rotation_lr},
                       {"params": [state.log_scale], "lr": cfg.scale_lr}]
        if not groups:
            return None
        for group in groups:
            group["params"][0].requires_grad_(True)
        return torch.optim.Adam(groups)

    def _observation_step(self, state: ObjectState, batch: ObservationBatch,
                          points_world: torch.Tensor, optimiser: torch.optim.Optimizer,
                          generator: torch.Generator, object_id: int, iteration: int,
                          size: tuple[SizeDistribution, torch.Tensor] | None = None,
                          prior_grad: torch.Tensor | None = None) -> float:
        terms = self.observation_losses(state, batch, points_world, generator)
        total = self.total_loss(terms)
        if state.detail_sdf is not None and state.detail_sdf.requires_grad:
            terms["detail"] = self.detail_penalty(state)
            total = total + terms["detail"]
        if self.shape.canonical_frame == "proportional" and self.config.aspect_weight > 0:
            log_s = state.log_scale
            terms["aspect"] = self.config.aspect_weight * ((log_s - log_s.mean()) ** 2).sum()
            total = total + terms["aspect"]
        if size is not None:
            distribution, axes = size
            terms["size"] = self.config.size_prior_weight * distribution.nll(state.log_scale, axes)
            total = total + terms["size"]
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        if prior_grad is not None and state.z.grad is not None:
            state.z.grad += prior_grad.to(state.z.dtype)
        if self.config.upright and state.rotvec.grad is not None:
            state.rotvec.grad[:2] = 0.0
        optimiser.step()
        prefix = f"objects/{object_id}/loss"
        for name, value in terms.items():
            self.sink.log_scalar(f"{prefix}/{name}", float(value.detach()), iteration)
        self.sink.log_scalar(f"{prefix}/total", float(total.detach()), iteration)
        return float(total.detach())

    def _prior_step(self, state: ObjectState, mode: Mode, cond: Condition,
                    generator: torch.Generator, object_id: int, iteration: int,
                    points_world: torch.Tensor, progress: float,
                    apply: bool = True) -> torch.Tensor | None:
        """A prior step; with ``apply`` False the weighted Delta is returned for the
        observation steps' gradient instead (``MapperConfig.prior_gradient_weight``)."""
        cfg = self.config
        t_range = annealed_t_range(cfg.prior_t_range, cfg.prior_t_anneal, progress)
        delta = mode.prior_step.delta(self.prior, state.z.detach(), cond, cfg.prior_k,
                                      t_range, generator)
        if cfg.prior_observed_weight < 1.0:
            with torch.no_grad():
                points_obj = ((points_world - state.t) @ so3_exp_t(state.rotvec)
                              ) / torch.exp(state.log_scale)
            delta = delta * coverage_weights(points_obj, self.shape.latent_spec,
                                             cfg.prior_observed_weight)
        self.sink.log_scalar(f"objects/{object_id}/prior/delta_norm", float(delta.norm()),
                             iteration)
        if not apply:
            return cfg.prior_gradient_weight * delta
        with torch.no_grad():
            state.z -= prior_step_size(cfg, cond) * delta.to(state.z.dtype)
        return None

    def _prior_in_optimiser(self, state: ObjectState,
                            optimiser: torch.optim.Optimizer | None) -> bool:
        """The prior's Delta goes into the observation steps' gradient (rather than a plain
        step): the weight asks for it and an optimiser moves the latent."""
        return (self.config.prior_gradient_weight > 0.0 and optimiser is not None
                and any(p is state.z for g in optimiser.param_groups for p in g["params"]))

    def world_mesh_of(self, mapped: MappedObject, resolution: int | None = None):
        """The world-frame mesh of a mapped object's field (latent + detail grids) at a
        marching-cubes ``resolution`` (default ``config.mesh_resolution``); None without a
        surface."""
        return self._world_mesh(mapped.latent, mapped.pose, mapped.detail, mapped.base,
                                resolution)

    # ------------------------------------------------------------------ helpers
    def _initial_latent(self, prompt: str, how: str) -> torch.Tensor:
        if how not in LATENT_INITS:
            raise InputError(f"unknown latent initialisation '{how}'; known: {sorted(LATENT_INITS)}")
        generator = torch.Generator().manual_seed(self.config.seed)
        z = LATENT_INITS[how](self.prior, prompt, generator)
        if z.shape != (self.shape.latent_spec.size,):
            raise InputError(f"latent initialisation '{how}' gave shape {tuple(z.shape)}, "
                             f"expected ({self.shape.latent_spec.size},)")
        return z

    def _world_mesh(self, latent: torch.Tensor, pose: ObjectPose,
                    detail: torch.Tensor | None = None, base: str = "decoder",
                    resolution: int | None = None):
        resolution = self.config.mesh_resolution if resolution is None else int(resolution)
        try:
            from gom_graph.shape.mesh import extract_mesh, mesh_to_world
        except ImportError:
            log.warning("gom_graph.shape.mesh is unavailable; the object gets no mesh")
            return None
        if detail is None and base == "decoder":
            mesh = self.shape.extract_mesh(latent, resolution)
        else:
            detail = zero_detail(self.config.detail.spec) if detail is None else detail
            mesh = extract_mesh(self.code_field, object_code(latent, detail, base), resolution)
        return None if mesh is None else mesh_to_world(mesh, pose)
