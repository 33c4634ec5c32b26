"""What every back-end keeps about an object, and the helpers that turn it into graph values,
factors and results.

Shared by the batch solver (``graph.batch``), the host-graph object layer
(``graph.object_layer``) and the incremental mapper (``graph.incremental``); it imports none of
them.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol

import gtsam
import numpy as np
import torch

from gom_graph.errors import InputError
from gom_graph.factors.priors import log_scale_prior, pose_prior, up_axis_factor
from gom_graph.factors.rendering import float64_field
from gom_graph.geometry import make_T, so3_exp, so3_log
from gom_graph.graph import keys
from gom_graph.results import MappedObject
from gom_graph.shape.detail import DetailConfig, DetailField, DetailSpec, object_code, zero_detail
from gom_graph.types import ObjectPose, RGBDFrame
from gom_graph.viz.sink import Sink


# ----------------------------------------------------------------------------- interfaces
class LatentRefiner(Protocol):
    """What the back-end needs from an object mapper (``ObjectMapper`` satisfies it)."""

    def initialise(self, observations: list, prompt: str) -> Any:
        """ObjectState (z, t, rotvec, log_scale tensors) from the first observations."""

    def refine(self, state: Any, observations: list, prompt: str, iterations: int,
               optimise_pose: bool = False) -> tuple[Any, list[float]]:
        """Refined ObjectState and the loss history."""


def make_observation(frame: RGBDFrame, mask: np.ndarray) -> Any:
    """An ``ObjectObservation(frame, mask)`` of the object mapper."""
    from gom_graph.mapping.observations import ObjectObservation

    return ObjectObservation(frame=frame, mask=mask)


def default_refiner(prior: Any, sink: Sink, mapper_config: Any = None) -> LatentRefiner:
    """The package's ObjectMapper (imported lazily: the graph does not need it to load)."""
    from gom_graph.mapping import object_mapper

    config = object_mapper.MapperConfig() if mapper_config is None else mapper_config
    return object_mapper.ObjectMapper(prior, config, sink)


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class ObjectPriorConfig:
    """Weak priors that keep every object determinate (an object seen once included)."""

    sigma_rot: float = 0.5
    """Object pose prior around its initialisation, radians."""
    sigma_trans: float = 0.5
    """Metres."""
    sigma_log_scale: float = 0.5
    """Log-scale prior around its initialisation."""
    up_axis_sigma: float | None = 0.05
    """Up-axis prior (object z along world z); None disables it."""


# ----------------------------------------------------------------------------- records
@dataclass
class ObjectRecord:
    """Everything the back-end keeps about one object."""

    object_id: int
    """The object's id (its association track id)."""
    label: str
    """Category label of its detections."""
    state: Any
    """ObjectState of the mapper (z, t, rotvec, log_scale)."""
    observations: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(frame index, boolean mask)."""
    losses: list[float] = field(default_factory=list)
    """Observation loss of every refinement iteration so far."""

    @property
    def pose_key(self) -> int:
        return keys.object_pose_key(self.object_id)

    @property
    def scale_key(self) -> int:
        return keys.object_scale_key(self.object_id)


def state_pose(state: Any) -> tuple[gtsam.Pose3, np.ndarray]:
    """(rigid Pose3, log-scale (3,)) of an ObjectState."""
    as_np = lambda x: np.asarray(torch.as_tensor(x).detach().double().cpu().numpy())  # noqa: E731
    T = make_T(so3_exp(as_np(state.rotvec).reshape(3)), as_np(state.t).reshape(3))
    return gtsam.Pose3(T), as_np(state.log_scale).reshape(3)


def with_pose(state: Any, pose: gtsam.Pose3, log_scale: np.ndarray) -> Any:
    """Copy of an ObjectState with a new pose (tensors keep their dtype)."""
    like = torch.as_tensor(state.t)
    t = lambda x: torch.tensor(np.array(x, dtype=np.float64), dtype=like.dtype)  # noqa: E731
    fields = dict(t=t(pose.translation()), rotvec=t(so3_log(pose.rotation().matrix())),
                  log_scale=t(log_scale))
    if dataclasses.is_dataclass(state):
        return dataclasses.replace(state, **fields)
    new = copy.copy(state)
    for name, value in fields.items():
        setattr(new, name, value)
    return new


def with_camera(frame: RGBDFrame, T_world_cam: np.ndarray) -> RGBDFrame:
    """The frame with its pose replaced by the current estimate."""
    return dataclasses.replace(frame, T_world_cam=np.asarray(T_world_cam, dtype=np.float64))


# ----------------------------------------------------------------------------- fields and codes
def detail_spec(prior: Any, mapper_config: Any = None) -> DetailSpec | None:
    """Detail grid sizes of the objects' codes: the mapper config's (or the default), or None
    when the prior's shape model is not a network (analytic stand-ins read their raw latents)."""
    if not prior.shape_model.is_network or prior.shape_model.latent_spec is None:
        return None
    return getattr(mapper_config, "detail", DetailConfig()).spec


def object_field(prior: Any, spec: DetailSpec | None) -> Any:
    """The float64 field model of the rendering factors: the combined field
    (``shape.detail.DetailField``) over object codes, or the decoder alone without a spec."""
    shape = prior.shape_model
    decoder = float64_field(shape.decoder)
    return decoder if spec is None else DetailField(decoder, shape.latent_spec.shape, spec)


def state_detail(state: Any) -> torch.Tensor | None:
    """The state's flat detail vector [sdf residual | colour residual], None without grids."""
    sdf, rgb = getattr(state, "detail_sdf", None), getattr(state, "detail_rgb", None)
    if sdf is None or rgb is None:
        return None
    return torch.cat([torch.as_tensor(sdf).reshape(-1), torch.as_tensor(rgb).reshape(-1)]).detach()


def object_latent(prior: Any, state: Any, spec: DetailSpec | None = None) -> torch.Tensor:
    """What the factors' field reads for a state, float64 and detached (held fixed): with a
    detail ``spec`` the code [latent | base | detail] (zero detail for a state without grids),
    else the raw latent of the decoder."""
    latent = prior.shape_model.denormalise(torch.as_tensor(state.z).detach()).detach().double()
    if spec is None:
        return latent
    detail = state_detail(state)
    detail = zero_detail(spec, torch.float64) if detail is None else detail.double()
    return object_code(latent, detail, getattr(state, "base", "decoder"))


# ----------------------------------------------------------------------------- graph pieces
def object_values(record: ObjectRecord) -> gtsam.Values:
    """Initial values of the object's pose and log-scale keys."""
    values = gtsam.Values()
    pose, log_scale = state_pose(record.state)
    values.insert(record.pose_key, pose)
    values.insert(record.scale_key, log_scale)
    return values


def object_prior_factors(record: ObjectRecord, config: ObjectPriorConfig,
                         pose_key: int | None = None, scale_key: int | None = None,
                         weight: float = 1.0) -> gtsam.NonlinearFactorGraph:
    """Weak pose and log-scale priors at the object's initialisation (+ the up-axis prior), with
    their information times ``weight``: the observations' weight against the odometry
    (``RenderFactorConfig.observation_weight``), so that an object's priors keep their strength
    against its own observations whatever that weight."""
    if not weight > 0:
        raise InputError(f"the object priors' weight must be > 0, got {weight}")
    pose_key = record.pose_key if pose_key is None else pose_key
    scale_key = record.scale_key if scale_key is None else scale_key
    pose, log_scale = state_pose(record.state)
    k = 1.0 / np.sqrt(weight)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(pose_prior(pose_key, pose, k * config.sigma_rot, k * config.sigma_trans))
    graph.add(log_scale_prior(scale_key, log_scale, k * config.sigma_log_scale))
    if config.up_axis_sigma is not None:
        graph.add(up_axis_factor(pose_key, k * config.up_axis_sigma))
    return graph


def joint_covariance(source: gtsam.Marginals | gtsam.ISAM2, pose_key: int, scale_key: int) -> np.ndarray:
    """9x9 marginal covariance of [rot, trans, log-scale] of one object."""
    cov = np.asarray(source.jointMarginalCovariance(gtsam.KeyVector([pose_key, scale_key])).fullMatrix())
    assert cov.shape == (9, 9), cov.shape
    return cov


# ----------------------------------------------------------------------------- results
def mapped_object(record: ObjectRecord, prior: Any, pose: gtsam.Pose3, log_scale: np.ndarray,
                  covariance: np.ndarray | None, mesh_resolution: int = 0,
                  spec: DetailSpec | None = None, prompt: str | None = None) -> MappedObject:
    """The object's estimate, its detail grids included; with ``mesh_resolution`` > 0 also
    its world mesh (marching cubes of the combined field at that grid resolution).
    ``prompt``: the text its shape was conditioned on (default: its label)."""
    object_pose = ObjectPose(pose.rotation().matrix(), pose.translation(), np.exp(log_scale))
    latent = prior.shape_model.denormalise(torch.as_tensor(record.state.z).detach())
    detail = state_detail(record.state)
    mapped = MappedObject(
        object_id=record.object_id, category=record.label,
        prompt=record.label if prompt is None else prompt,
        pose=object_pose, latent=latent, loss_history=list(record.losses),
        observed_frames=sorted({f for f, _ in record.observations}),
        pose_covariance=covariance, detail=None if detail is None else detail.float(),
        base=getattr(record.state, "base", "decoder"))
    mapped.mesh_world = world_mesh(prior, mapped, mesh_resolution, spec)
    return mapped


def world_mesh(prior: Any, mapped: MappedObject, resolution: int,
               spec: DetailSpec | None = None) -> Any:
    """World-frame mesh of a mapped object's field: the combined field when it has detail
    grids (``spec``: their sizes, default the mapper's), else the decoded latent alone (None
    when ``resolution`` is 0 or the field has no surface)."""
    if resolution <= 0:
        return None
    from gom_graph.shape.mesh import extract_mesh, mesh_to_world

    shape = prior.shape_model
    if mapped.detail is None:
        mesh = shape.extract_mesh(mapped.latent, resolution)
    else:
        field = DetailField(shape.decoder, shape.latent_spec.shape, spec or DetailConfig().spec)
        mesh = extract_mesh(field, mapped.code(), resolution)
    return None if mesh is None else mesh_to_world(mesh, mapped.pose)
