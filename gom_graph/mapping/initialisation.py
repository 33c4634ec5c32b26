"""Initial 9-DoF pose and latent of an object, before any rendering.

Pose (see docs/mapping.md for the reasoning):

1. A template: surface points (and normals) of a shape latent, by marching cubes on the decoded
   sdf, in the canonical frame. Normally the prompt's mean latent (the category's mean shape);
   the prior-icp baseline uses a sampled latent instead.
2. Yaw hypotheses: objects stand upright in a z-up world, so only yaw is unknown. The
   hypotheses are ``yaw_0 + k 2 pi / n``, with ``yaw_0`` the principal horizontal axis of the
   observed points, so that with n = 4 every hypothesis has its box axes along the point
   cloud's axes.
3. A box per hypothesis from the observed extents in that yaw frame. One-sided views hide the
   extent along an axis the cameras only look along (``seen_axes``); such an axis is completed
   from the category's typical half-extents (the prior's optional ``typical_half_extents``
   hook, else ``category_half_extents``, else ``default_aspect``) scaled to the seen axes, and
   the box grows *away* from the cameras (the visible points are its near face). With metric
   typical sizes, an axis observed far thinner than the category's (``thin_axes``) is
   completed the same way; the yaw is still chosen on the observed boxes (step 5).
4. Point-to-plane ICP (open3d) from the observed points to the posed template, coarse to fine,
   each stage projected back to a yaw-only rotation about the object centre.
5. Each hypothesis is scored by ``(1 - fitness) + rmse_weight * rmse / d + free_space_weight *
   violation (+ size_weight * mean |log(scale / typical)|)``, fitness and rmse at one distance
   ``d`` for all hypotheses. ``violation`` is the fraction of template points that project in
   front of an observed depth (the cameras saw through them). ICP alone picks by fitness and
   falls into rotated / mirrored local minima; the free-space term separates them because a
   wrong yaw puts template surface where the cameras saw background.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from gom_graph.errors import InputError
from gom_graph.geometry import rot_z, yaw_of
from gom_graph.mapping.observations import ObservationBatch
from gom_graph.prior.base import ShapePrior
from gom_graph.shape.field import ShapeDecoder
from gom_graph.types import ObjectPose

log = logging.getLogger(__name__)


@dataclass
class PoseInitConfig:
    """Settings of the ICP pose initialisation."""

    n_yaw_hypotheses: int = 4
    """Yaw hypotheses, evenly spaced from the principal horizontal axis of the points."""
    template_points: int = 2000
    """Surface points sampled from the template shape."""
    template_resolution: int = 32
    """Marching-cubes grid resolution over the canonical box."""
    icp_thresholds: tuple[float, ...] = (0.4, 0.2, 0.1)
    """ICP correspondence distances, coarse to fine, as fractions of the box's mean half-extent."""
    icp_min_threshold: float = 0.01
    """Floor on the ICP correspondence distance (metres; depth noise)."""
    icp_iterations: int = 20
    """ICP iterations per stage."""
    free_space_margin: float = 0.03
    """A template point violates free space when it is this far (metres) in front of the
    observed depth it projects onto."""
    free_space_weight: float = 2.0
    """Weight of the free-space violation fraction in the hypothesis cost."""
    rmse_weight: float = 0.5
    """Weight of the inlier RMSE (in units of the final ICP threshold) in the hypothesis cost."""
    two_sided_ratio: float = 0.25
    """An axis counts as seen from both sides when cameras lie on both sides of the object
    with a direction cosine of at least this much along it (see ``seen_axes``)."""
    face_visible_cos: float = 0.5
    """A face counts as seen (so the extents it spans are observed in full) when some camera
    looks at it with at least this direction cosine (60 degrees from its normal); grazing views
    see too little of a face to trust its extent."""
    size_weight: float = 0.5
    """Weight of ``mean |log(scale / typical)|`` in the hypothesis cost, when the typical
    half-extents are metric (from the prior or ``category_half_extents``)."""
    category_half_extents: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """Typical half-extents (metres, or just ratios) per category, used when the prior has no
    ``typical_half_extents`` hook (e.g. the training set's means)."""
    prior_sizes: bool = False
    """Without a hook or ``category_half_extents`` entry, take the mean of the prior's size
    distribution of the prompt (``ShapePrior.size_distribution``: the bundled prior's training
    shapes) as its typical half-extents."""
    default_aspect: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Typical half-extent ratios when neither the prior nor ``category_half_extents`` knows
    the prompt's category."""
    max_icp_shift: float = 0.5
    """ICP may move the box centre by at most this fraction of the box's largest half-extent;
    a hypothesis whose ICP slides further (point-to-plane ICP slides freely along a large plane
    such as a table top) keeps its unaligned box pose instead."""
    extent_percentile: float = 2.0
    """Robust extents: the [p, 100 - p] percentiles of the points along each axis."""
    floor_z: float | None = None
    """If set, objects are assumed to stand on a floor at this world height: the box's bottom
    extends down to it (the lower part of an object is often occluded by what stands in front).
    Off by default: objects on tables break the assumption (see ``floor_contact``). The
    pipeline's floor stage sets it (``floor.estimate``)."""
    room_yaw: float | None = None
    """Yaw (radians) of the room's walls: the yaw hypotheses then also include
    ``room_yaw + k * 90 deg`` (most furniture stands square to the walls; ICP refines each and
    the usual cost picks). None: only the hypotheses from the points' principal axis. The
    pipeline's floor stage sets it (``floor.walls``)."""
    thin_extent_ratio: float | None = 0.35
    """With metric typical half-extents (the prior's hook, ``category_half_extents`` or
    ``prior_sizes``): a horizontal axis counts as unseen, and is completed like one, when its
    observed half-extent is below this share of the typical one scaled by the box's height
    (``thin_axes``); the face that would have shown its extent was occluded (a sofa seen from
    behind gives a 10 cm slab of its back panel). None: off; without metric typical sizes the
    rule never acts."""
    thin_any_heading: bool = False
    """Judge thinness (``thin_extent_ratio``) against the category's smaller typical horizontal
    half-extent on both axes, not against the typical extent of the same axis: the box's heading
    may be a quarter turn off, so a cabinet's depth seen along the axis meant for its width is
    not called thin. False: each axis against its own typical extent."""
    refit_turn_deg: float | None = 10.0
    """When ICP turns a yaw hypothesis's box by more than this (degrees), the box is fitted to
    the points again in the turned frame and aligned again: a box fitted in a frame that is not
    the object's spans the points' diagonal extents, and ICP turns it without resizing it.
    None: never."""
    floor_contact: float | None = None
    """Only boxes whose observed bottom is at most this far (metres) above ``floor_z`` are
    extended down to it: an object on a table keeps its own bottom. None: every box."""


    def __post_init__(self) -> None:
        if self.thin_extent_ratio is not None and not 0.0 < self.thin_extent_ratio <= 1.0:
            raise InputError(f"thin_extent_ratio must be in (0, 1] or None, got "
                             f"{self.thin_extent_ratio}")
        if self.refit_turn_deg is not None and not 0.0 <= self.refit_turn_deg <= 180.0:
            raise InputError(f"refit_turn_deg must be in [0, 180] degrees or None, got "
                             f"{self.refit_turn_deg}")


@dataclass
class PoseHypothesis:
    """One scored yaw hypothesis."""

    yaw: float
    pose: ObjectPose
    fitness: float
    rmse: float
    violation: float
    cost: float = field(init=False)

    def score(self, config: PoseInitConfig, threshold: float,
              typical: np.ndarray | None = None) -> "PoseHypothesis":
        self.cost = ((1.0 - self.fitness) + config.rmse_weight * self.rmse / threshold
                     + config.free_space_weight * self.violation)
        if typical is not None:
            self.cost += config.size_weight * float(np.mean(np.abs(np.log(self.pose.scale
                                                                          / typical))))
        return self


# ----------------------------------------------------------------------------- templates
def box_surface_points(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals on the surface of the canonical box [-1, 1]^3."""
    axis = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    points = rng.uniform(-1.0, 1.0, (n, 3))
    points[np.arange(n), axis] = sign
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return points, normals


@torch.no_grad()
def latent_surface_points(decoder: ShapeDecoder, latent: torch.Tensor, n: int,
                          resolution: int = 32, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and normals (canonical frame) of a raw latent (C, R, R, R).

    Marching cubes on the decoded sdf over [-1.1, 1.1]^3; a latent whose sdf has no zero
    crossing there falls back to the box surface (logged)."""
    import trimesh
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(seed)
    lin = torch.linspace(-1.1, 1.1, resolution)
    grid = torch.stack(torch.meshgrid(lin, lin, lin, indexing="ij"), -1)
    sdf, _ = decoder(latent, grid.reshape(-1, 3))
    volume = sdf.reshape(resolution, resolution, resolution).numpy()
    if not (volume.min() < 0 < volume.max()):
        log.warning("template latent has no surface in the box; using the box surface")
        return box_surface_points(n, rng)
    step = 2.2 / (resolution - 1)
    verts, faces, _, _ = marching_cubes(volume, 0.0, spacing=(step, step, step))
    mesh = trimesh.Trimesh(verts - 1.1, faces, process=False)
    if mesh.area <= 0:
        return box_surface_points(n, rng)
    points, face_idx = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 31)))
    # marching_cubes orients faces so that normals point toward increasing values (outward)
    return np.asarray(points), np.asarray(mesh.face_normals[face_idx])


# ----------------------------------------------------------------------------- boxes
def principal_yaw(points: np.ndarray) -> float:
    """Angle of the principal axis of the points' horizontal spread."""
    xy = points[:, :2] - points[:, :2].mean(0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    major = vecs[:, -1]
    return float(np.arctan2(major[1], major[0]))


def _valid_extents(value) -> np.ndarray | None:
    if value is None:
        return None
    value = np.asarray(value, dtype=np.float64).reshape(-1)
    if value.shape != (3,) or not np.all(np.isfinite(value)) or not np.all(value > 0):
        return None
    return value


def typical_half_extents(prior: ShapePrior, prompt: str,
                         config: PoseInitConfig) -> np.ndarray | None:
    """The prompt's typical metric half-extents: the prior's optional
    ``typical_half_extents(prompt)`` hook, else ``config.category_half_extents`` of the
    prompt's category, else (``config.prior_sizes``) the mean of the prior's
    ``size_distribution(prompt)``, else None."""
    hook = getattr(prior, "typical_half_extents", None)
    value = _valid_extents(hook(prompt)) if callable(hook) else None
    if value is None and config.category_half_extents:
        category = prior.encode_prompt(prompt).category
        value = _valid_extents(config.category_half_extents.get(category))
    if value is None and config.prior_sizes:
        sizes = prior.size_distribution(prompt) if hasattr(prior, "size_distribution") else None
        value = None if sizes is None else _valid_extents(sizes.mean_m)
    return value


def typical_aspect(prior: ShapePrior, prompt: str, config: PoseInitConfig) -> np.ndarray:
    """``typical_half_extents``, else ``config.default_aspect`` (ratios only)."""
    value = typical_half_extents(prior, prompt, config)
    return value if value is not None else np.asarray(config.default_aspect, dtype=np.float64)


def seen_axes(cosines: np.ndarray, ratio: float, face_cos: float) -> list[bool]:
    """Whether the extent along each horizontal box axis was observed in full.

    ``cosines`` (N, 3) are the camera directions from the box centre, in the box frame. Axis i
    is seen in full when cameras lie on both of its sides, or when some camera sees a face that
    spans it (a face whose normal is the other horizontal axis j: |cos_j| >= face_cos). An axis
    the cameras only look *along* keeps its depth hidden behind the visible face."""
    out = []
    for i in range(2):
        j = 1 - i
        two_sided = cosines[:, i].max() > ratio and cosines[:, i].min() < -ratio
        spanning_face = np.abs(cosines[:, j]).max() >= face_cos
        out.append(bool(two_sided or spanning_face))
    return out


def hidden_axes(pose: ObjectPose, camera_centres: np.ndarray,
                config: PoseInitConfig) -> list[bool]:
    """Which box axes (x, y, z) of an upright ``pose`` the cameras do not see in full
    (``seen_axes`` on the horizontal ones; the height is always seen)."""
    cams = (np.asarray(camera_centres, dtype=np.float64) - pose.t_world_obj) @ pose.R_world_obj
    cosines = cams / np.linalg.norm(cams, axis=1, keepdims=True).clip(1e-9)
    seen = seen_axes(cosines, config.two_sided_ratio, config.face_visible_cos)
    return [not seen[0], not seen[1], False]


def thin_axes(half: np.ndarray, height_half: float, typical: np.ndarray,
              ratio: float, any_heading: bool = False) -> list[bool]:
    """Which horizontal box axes are implausibly thin for the category: an observed
    half-extent below ``ratio`` times the typical one, scaled by how the box's height compares
    with the typical height (so a small object of the category is not called thin). With
    ``any_heading`` each axis is compared with the smaller typical horizontal half-extent."""
    k = height_half / max(float(typical[2]), 1e-9)
    ref = [min(float(typical[0]), float(typical[1]))] * 2 if any_heading else \
        [float(typical[0]), float(typical[1])]
    return [bool(half[i] < ratio * k * ref[i]) for i in range(2)]


def box_from_points(points: np.ndarray, yaw: float, camera_centres: np.ndarray,
                    aspect: np.ndarray, config: PoseInitConfig,
                    typical: np.ndarray | None = None) -> ObjectPose:
    """Upright box (pose with yaw ``yaw``) around the points, completed along the horizontal
    axes whose extent the cameras could not see (see ``seen_axes``) and, given the metric
    ``typical`` half-extents and ``config.thin_extent_ratio``, along axes whose observed extent
    is implausibly thin (``thin_axes``: the face that would show it was occluded)."""
    R = rot_z(yaw)
    q = points @ R
    lo = np.percentile(q, config.extent_percentile, axis=0)
    hi = np.percentile(q, 100.0 - config.extent_percentile, axis=0)
    half = np.maximum((hi - lo) / 2.0, 1e-3)
    cams = camera_centres @ R - (hi + lo) / 2.0
    cosines = cams / np.linalg.norm(cams, axis=1, keepdims=True).clip(1e-9)
    seen = seen_axes(cosines, config.two_sided_ratio, config.face_visible_cos)
    on_floor = config.floor_z is not None and lo[2] > config.floor_z and (
        config.floor_contact is None or lo[2] - config.floor_z <= config.floor_contact)
    if typical is not None and config.thin_extent_ratio is not None:
        height_half = (hi[2] - config.floor_z) / 2.0 if on_floor else half[2]
        thin = thin_axes(half, height_half, typical, config.thin_extent_ratio,
                         config.thin_any_heading)
        seen = [s and not t for s, t in zip(seen, thin)]
    reference = [i for i in range(2) if seen[i]] or [0, 1]
    k = max(half[i] / aspect[i] for i in reference)
    centre = (hi + lo) / 2.0
    for i in range(2):
        if seen[i]:
            continue
        completed = max(half[i], k * aspect[i])
        toward_cameras = np.mean(cams[:, i]) > 0
        centre[i] = hi[i] - completed if toward_cameras else lo[i] + completed
        half[i] = completed
    if on_floor:
        half[2] = (hi[2] - config.floor_z) / 2.0
        centre[2] = (hi[2] + config.floor_z) / 2.0
    return ObjectPose(R, R @ centre, half)


# ----------------------------------------------------------------------------- ICP
def _posed_template(pose: ObjectPose, points_obj: np.ndarray,
                    normals_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    points = pose.to_world(points_obj)
    normals = (normals_obj / pose.scale) @ pose.R_world_obj.T
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    return points, normals


def _yaw_only(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot_z(yaw_of(T[:3, :3]))
    out[:3, 3] = T[:3, 3]
    return out


def icp_align(points_world: np.ndarray, pose: ObjectPose, points_obj: np.ndarray,
              normals_obj: np.ndarray, config: PoseInitConfig,
              eval_threshold: float | None = None) -> tuple[ObjectPose, float, float, float]:
    """Yaw-only point-to-plane ICP of the observed points onto the posed template.

    Returns (aligned pose, fitness, inlier rmse, evaluation threshold). The ICP stages'
    distances scale with the box; fitness and rmse are evaluated at ``eval_threshold`` (default:
    the last stage's), which should be the same for hypotheses that are compared, or larger
    boxes win by their larger threshold. Coordinates are centred on the object so that dropping
    the roll / pitch of each ICP result barely moves it."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    centre = pose.t_world_obj.copy()
    target_pts, target_nrm = _posed_template(pose, points_obj, normals_obj)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world - centre))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target_pts - centre))
    target.normals = o3d.utility.Vector3dVector(target_nrm)
    size = float(np.mean(pose.scale))
    T = np.eye(4)
    threshold = config.icp_min_threshold
    criteria = reg.ICPConvergenceCriteria(max_iteration=config.icp_iterations)
    for fraction in config.icp_thresholds:
        threshold = max(fraction * size, config.icp_min_threshold)
        result = reg.registration_icp(source, target, threshold, T,
                                      reg.TransformationEstimationPointToPlane(), criteria)
        T = _yaw_only(result.transformation)
    threshold = threshold if eval_threshold is None else eval_threshold
    final = reg.evaluate_registration(source, target, threshold, T)
    # T maps observed points onto the template: the object moves by T^-1
    T_inv = np.linalg.inv(T)
    R = T_inv[:3, :3] @ pose.R_world_obj
    t = T_inv[:3, :3] @ (pose.t_world_obj - centre) + T_inv[:3, 3] + centre
    return ObjectPose(R, t, pose.scale), float(final.fitness), float(final.inlier_rmse), threshold


def evaluate_alignment(points_world: np.ndarray, pose: ObjectPose, points_obj: np.ndarray,
                       normals_obj: np.ndarray, threshold: float) -> tuple[float, float]:
    """(fitness, inlier rmse) of the observed points against the template at ``pose``."""
    import open3d as o3d

    target_pts, _ = _posed_template(pose, points_obj, normals_obj)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target_pts))
    result = o3d.pipelines.registration.evaluate_registration(source, target, threshold, np.eye(4))
    return float(result.fitness), float(result.inlier_rmse)


def free_space_violation(points_world: np.ndarray, batch: ObservationBatch,
                         margin: float) -> float:
    """Fraction of the points (that land on a valid depth pixel of some view) lying more than
    ``margin`` in front of the observed depth there."""
    seen = violated = 0
    for T_world_cam, depth, intr in zip(batch.T_world_cam, batch.depth_images, batch.intrinsics):
        p = (points_world - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        z = p[:, 2]
        front = z > 1e-6
        u = np.floor(intr.fx * p[front, 0] / z[front] + intr.cx).astype(int)
        v = np.floor(intr.fy * p[front, 1] / z[front] + intr.cy).astype(int)
        inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        d = depth[v[inside], u[inside]]
        valid = d > 0
        seen += int(valid.sum())
        violated += int((z[front][inside][valid] < d[valid] - margin).sum())
    return violated / seen if seen else 0.0


def initialise_pose(batch: ObservationBatch, points_obj: np.ndarray, normals_obj: np.ndarray,
                    aspect: np.ndarray, config: PoseInitConfig,
                    typical: np.ndarray | None = None) -> tuple[ObjectPose, list[PoseHypothesis]]:
    """Best-scoring upright pose over the yaw hypotheses, and all hypotheses (best first).

    ``aspect``: half-extent ratios for completing unseen extents; ``typical``: metric typical
    half-extents, when known, add the size term to the cost."""
    points = batch.points_world
    if len(points) < 3:
        raise InputError("pose initialisation needs at least 3 observed points")
    if config.n_yaw_hypotheses < 1:
        raise InputError("n_yaw_hypotheses must be at least 1")
    yaw0 = principal_yaw(points)
    spread = (np.percentile(points, 100 - config.extent_percentile, axis=0)
              - np.percentile(points, config.extent_percentile, axis=0))
    eval_threshold = max(config.icp_thresholds[-1] * float(np.mean(spread)) / 2.0,
                         config.icp_min_threshold)
    yaws = [yaw0 + 2.0 * np.pi * k / config.n_yaw_hypotheses
            for k in range(config.n_yaw_hypotheses)]
    if config.room_yaw is not None:
        yaws += [config.room_yaw + 0.5 * np.pi * k for k in range(4)]
    hypotheses = []
    for yaw in yaws:
        box, pose, fitness, rmse, threshold = box_and_alignment(
            points, yaw, batch.camera_centres, aspect, points_obj, normals_obj, config,
            eval_threshold)
        template_world, _ = _posed_template(pose, points_obj, normals_obj)
        violation = free_space_violation(template_world, batch, config.free_space_margin)
        hypothesis = PoseHypothesis(yaw, pose, fitness, rmse, violation).score(config, threshold,
                                                                                typical)
        # a box completed along a thin axis is the hypothesis's pose, but the yaw is chosen by
        # the boxes of what was observed: completing a wrong yaw's thin axis would otherwise
        # bring its box nearer the typical size and let it win
        completed = (box_from_points(points, box_yaw(box), batch.camera_centres, aspect, config,
                                     typical)
                     if typical is not None and config.thin_extent_ratio is not None else box)
        if not np.allclose(completed.scale, box.scale):
            hypothesis.pose = _aligned_box(points, completed, points_obj, normals_obj, config,
                                           eval_threshold)[0]
        hypotheses.append(hypothesis)
    hypotheses.sort(key=lambda h: h.cost)
    return hypotheses[0].pose, hypotheses


def box_yaw(pose: ObjectPose) -> float:
    """Yaw (radians) of an upright pose about world z."""
    return yaw_of(pose.R_world_obj)


def box_and_alignment(points: np.ndarray, yaw: float, camera_centres: np.ndarray,
                       aspect: np.ndarray, points_obj: np.ndarray, normals_obj: np.ndarray,
                       config: PoseInitConfig, eval_threshold: float
                       ) -> tuple[ObjectPose, ObjectPose, float, float, float]:
    """(box, aligned pose, fitness, rmse, threshold) of one yaw hypothesis: the box around the
    points in the yaw's frame and its ICP alignment. When ICP turns the box by more than
    ``config.refit_turn_deg``, the box is fitted again in the turned frame and aligned again
    (a box fitted in a frame at 45 degrees to the object spans its diagonals)."""
    box = box_from_points(points, yaw, camera_centres, aspect, config)
    aligned = _aligned_box(points, box, points_obj, normals_obj, config, eval_threshold)
    turn = (box_yaw(aligned[0]) - yaw + np.pi) % (2.0 * np.pi) - np.pi
    if config.refit_turn_deg is not None and abs(np.degrees(turn)) > config.refit_turn_deg:
        box = box_from_points(points, box_yaw(aligned[0]), camera_centres, aspect, config)
        aligned = _aligned_box(points, box, points_obj, normals_obj, config, eval_threshold)
    return (box, *aligned)


def _aligned_box(points: np.ndarray, box: ObjectPose, points_obj: np.ndarray,
                 normals_obj: np.ndarray, config: PoseInitConfig,
                 eval_threshold: float) -> tuple[ObjectPose, float, float, float]:
    """``icp_align`` from ``box``, or the box itself (evaluated there) when ICP slides further
    than ``max_icp_shift`` allows."""
    pose, fitness, rmse, threshold = icp_align(points, box, points_obj, normals_obj, config,
                                               eval_threshold)
    shift = float(np.linalg.norm(pose.t_world_obj - box.t_world_obj))
    if shift > config.max_icp_shift * box.scale.max():
        log.debug("ICP slid %.2f m from the box; keeping the box pose", shift)
        pose = box
        fitness, rmse = evaluate_alignment(points, box, points_obj, normals_obj, threshold)
    return pose, fitness, rmse, threshold


# ----------------------------------------------------------------------------- latents
def mean_latent_init(prior: ShapePrior, prompt: str, generator: torch.Generator) -> torch.Tensor:
    """The prompt's mean latent: an in-distribution, deterministic start whose shape is the
    one the ICP template came from."""
    return prior.mean_latent(prompt).detach().clone().to(torch.float32)


def gaussian_latent_init(prior: ShapePrior, prompt: str, generator: torch.Generator) -> torch.Tensor:
    """z ~ N(0, I) in the normalised latent space (a random, usually meaningless shape)."""
    return torch.randn(prior.shape_model.latent_spec.size, generator=generator)


def sampled_latent_init(prior: ShapePrior, prompt: str, generator: torch.Generator) -> torch.Tensor:
    """One DDIM sample of the prior for the prompt (the prior-icp baseline)."""
    return prior.sample(prompt, n=1, generator=generator)[0].detach().clone()


LATENT_INITS = {
    "mean": mean_latent_init,
    "gaussian": gaussian_latent_init,
    "sample": sampled_latent_init,
}
"""Latent initialisations by name (``MapperConfig.init_latent``)."""
