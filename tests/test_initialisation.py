"""ICP pose initialisation and observation preparation of the per-object mapper.

Also home of the tiny synthetic scene and the tiny test prior that tests/test_object_mapper.py
imports: a chair-like union of two boxes (non-symmetric under yaw), rendered with open3d into a
few 64 x 48 RGB-D frames, and a Gaussian "prior" around a latent fitted to that shape with a
small untrained-from-scratch decoder.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.geometry import rot_z
from gom_graph.mapping.initialisation import (PoseInitConfig, box_and_alignment,
                                              box_from_points, box_yaw,
                                              free_space_violation, initialise_pose,
                                              latent_surface_points)
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.mapping.observations import ObjectObservation, prepare_observations, sample_rays
from gom_graph.prior.base import Condition, NoiseSchedule, ShapePrior
from gom_graph.shape.field import LatentSpec, ShapeDecoder
from gom_graph.shape.model import ShapeModel
from gom_graph.types import CameraIntrinsics, ObjectPose, RGBDFrame

# ----------------------------------------------------------------------------- the test object
# canonical parts (centre, half size): a seat and a back rest at -x; union AABB = [-1, 1]^3
PARTS = [((0.0, 0.0, -0.5), (1.0, 1.0, 0.5)), ((-0.75, 0.0, 0.5), (0.25, 1.0, 0.5))]
PART_COLOURS = [(0.8, 0.25, 0.25), (0.25, 0.25, 0.8)]
TRUE_POSE = ObjectPose(rot_z(0.6), np.array([0.3, -0.2, 0.35]), np.array([0.3, 0.22, 0.35]))
INTRINSICS = CameraIntrinsics(70.0, 70.0, 32.0, 24.0, 64, 48)


def chair_sdf(points: np.ndarray) -> np.ndarray:
    """Exact sdf of the union of the parts (canonical frame)."""
    out = []
    for centre, half in PARTS:
        q = np.abs(points - np.asarray(centre)) - np.asarray(half)
        out.append(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))
    return np.minimum(*out)


def chair_colour(points: np.ndarray) -> np.ndarray:
    q = [np.abs(points - np.asarray(c)) - np.asarray(h) for c, h in PARTS]
    back = q[1].max(-1) < q[0].max(-1)
    return np.where(back[:, None], PART_COLOURS[1], PART_COLOURS[0])


def chair_surface(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the outer surface of the union."""
    import trimesh

    meshes = [trimesh.creation.box(extents=2 * np.asarray(h)).apply_translation(c)
              for c, h in PARTS]
    points, normals = [], []
    for mesh in meshes:
        p, f = trimesh.sample.sample_surface(mesh, 2 * n, seed=int(rng.integers(1 << 30)))
        points.append(p)
        normals.append(mesh.face_normals[f])
    points, normals = np.concatenate(points), np.concatenate(normals)
    outer = np.abs(chair_sdf(points + 1e-3 * normals)) > 5e-4
    keep = rng.choice(np.nonzero(outer)[0], n, replace=False)
    return points[keep], normals[keep]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam of an OpenCV camera at ``eye`` looking at ``target`` (z-up world)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def render_scene(azimuths_deg: list[float], pose: ObjectPose = TRUE_POSE,
                 radius: float = 1.6, height: float = 1.1) -> list[ObjectObservation]:
    """RGB-D frames of the object on a floor, one per camera azimuth, with its mask."""
    import open3d as o3d
    import trimesh

    scene = o3d.t.geometry.RaycastingScene()
    for centre, half in PARTS:
        box = trimesh.creation.box(extents=2 * np.asarray(half)).apply_translation(centre)
        verts = pose.to_world(np.asarray(box.vertices))
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                            o3d.core.Tensor(np.asarray(box.faces, dtype=np.uint32)))
    floor = trimesh.creation.box(extents=(6.0, 6.0, 0.02)).apply_translation((0, 0, -0.01))
    scene.add_triangles(o3d.core.Tensor(np.asarray(floor.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(floor.faces, dtype=np.uint32)))
    observations = []
    for k, az in enumerate(azimuths_deg):
        a = math.radians(az)
        eye = pose.t_world_obj + np.array([radius * math.cos(a), radius * math.sin(a), height])
        T_world_cam = look_at(eye, pose.t_world_obj)
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(INTRINSICS.K), o3d.core.Tensor(np.linalg.inv(T_world_cam)),
            INTRINSICS.width, INTRINSICS.height)
        hit = scene.cast_rays(rays)
        depth = hit["t_hit"].numpy().astype(np.float32)
        ids = hit["geometry_ids"].numpy().astype(np.int64)
        depth[~np.isfinite(depth)] = 0.0
        mask = ids <= 1
        r = rays.numpy()
        points_world = r[..., :3] + depth[..., None] * r[..., 3:]
        colour = np.full(depth.shape + (3,), 0.5)
        colour[mask] = chair_colour(pose.to_object(points_world[mask].astype(np.float64)))
        colour[depth == 0] = 0.0
        frame = RGBDFrame(k, float(k), (colour * 255).round().astype(np.uint8), depth,
                          INTRINSICS, T_world_cam, mask.astype(np.int32), {1: "chair"})
        observations.append(ObjectObservation(frame, mask))
    return observations


# ----------------------------------------------------------------------------- the test prior
class LinearSchedule(NoiseSchedule):
    def __init__(self, num_train_steps: int = 1000) -> None:
        self.num_train_steps = num_train_steps
        betas = torch.linspace(1e-4, 0.02, num_train_steps, dtype=torch.float64)
        self._abar = torch.cumprod(1 - betas, 0)

    def alphas_cumprod(self) -> torch.Tensor:
        return self._abar


def make_schedule() -> NoiseSchedule:
    try:
        from gom_graph.prior.schedule import CosineSchedule
    except ImportError:
        return LinearSchedule()
    return CosineSchedule(1000)


class GaussianTestPrior(ShapePrior):
    """Data ~ N(mu_category, std^2 I) in the (identity-normalised) latent space: its exact
    noise prediction is ``sigma_t (z_t - alpha_t mu) / (alpha_t^2 std^2 + sigma_t^2)``."""

    def __init__(self, decoder: ShapeDecoder, means: dict[str, torch.Tensor], std: float) -> None:
        self.shape_model = ShapeModel(decoder, decoder.spec)
        self.schedule = make_schedule()
        self.means = means
        self.std = std

    def encode_prompt(self, prompt: str) -> Condition:
        category = next((c for c in self.means if c in prompt.lower()), None)
        return Condition(prompt, None, category)

    def _mean(self, cond: Condition) -> torch.Tensor:
        if cond.category is None:
            return torch.stack(list(self.means.values())).mean(0)
        return self.means[cond.category]

    def predict_noise(self, z_t: torch.Tensor, cond: Condition, t: torch.Tensor) -> torch.Tensor:
        alpha, sigma = self.schedule.alpha_sigma(t)
        alpha, sigma = alpha[:, None], sigma[:, None]
        mu = self._mean(cond)[None]
        return sigma * (z_t - alpha * mu) / (alpha ** 2 * self.std ** 2 + sigma ** 2)

    def mean_latent(self, prompt: str) -> torch.Tensor:
        return self._mean(self.encode_prompt(prompt)).clone()


@lru_cache(maxsize=1)
def tiny_prior() -> GaussianTestPrior:
    """A small decoder and a latent fitted to the chair sdf (~2 s), as the "chair" mean; the
    "table" mean is a different (random) latent."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    spec = LatentSpec(channels=4, resolution=6, bound=1.15)
    decoder = ShapeDecoder(spec, hidden=32, n_layers=2, n_freqs=2)
    latent = torch.nn.Parameter(0.1 * torch.randn(spec.shape))
    surface, _ = chair_surface(1500, rng)
    optimiser = torch.optim.Adam([*decoder.parameters(), latent], lr=1e-2)
    for _ in range(250):
        pts = np.concatenate([rng.uniform(-1.15, 1.15, (768, 3)),
                              surface[rng.choice(len(surface), 768)] + rng.normal(0, 0.05, (768, 3))])
        p = torch.as_tensor(pts, dtype=torch.float32)
        sdf_t = torch.as_tensor(chair_sdf(pts), dtype=torch.float32).clamp(-0.3, 0.3)
        rgb_t = torch.as_tensor(chair_colour(pts), dtype=torch.float32)
        sdf, rgb = decoder(latent, p)
        loss = (sdf.clamp(-0.3, 0.3) - sdf_t).abs().mean() + ((rgb - rgb_t) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    for param in decoder.parameters():
        param.requires_grad_(False)
    chair = latent.detach().reshape(-1).clone()
    table = 0.5 * torch.randn(spec.size, generator=torch.Generator().manual_seed(1))
    return GaussianTestPrior(decoder, {"chair": chair, "table": table}, std=0.05)


@lru_cache(maxsize=4)
def scene(azimuths: tuple[float, ...] = (20.0, 140.0, 260.0)) -> tuple[ObjectObservation, ...]:
    return tuple(render_scene(list(azimuths)))


def yaw_error(R_est: np.ndarray, R_true: np.ndarray) -> float:
    R = R_est.T @ R_true
    return abs(math.degrees(math.atan2(R[1, 0], R[0, 0])))


# ----------------------------------------------------------------------------- tests
def test_rendered_scene_is_consistent() -> None:
    obs = scene()
    batch = prepare_observations(obs)
    # back-projected points lie on the object's surface
    sdf = chair_sdf(TRUE_POSE.to_object(batch.points_world)) * TRUE_POSE.scale.min()
    assert np.percentile(np.abs(sdf), 95) < 0.01
    assert batch.in_mask.sum() > 100 and (~batch.in_mask & batch.silhouette_valid).sum() > 100
    # world rays: the observed depth along a mask ray reaches the back-projected surface
    i = int(torch.nonzero(batch.in_mask & batch.depth_valid)[0])
    p = (batch.rays_o[i] + batch.depth[i] * batch.rays_d[i]).double().numpy()
    assert abs(chair_sdf(TRUE_POSE.to_object(p[None]))[0]) * 0.35 < 0.01


def test_ray_sampling_has_a_fixed_total_and_mix() -> None:
    batch = prepare_observations(scene())
    idx = sample_rays(batch, 200, 0.75, torch.Generator().manual_seed(0))
    assert idx.shape == (200,)
    assert int(batch.in_mask[idx].sum()) == 150
    assert bool(batch.silhouette_valid[idx].all())


def test_icp_recovers_pose_with_the_exact_template() -> None:
    batch = prepare_observations(scene())
    points_obj, normals_obj = chair_surface(2000, np.random.default_rng(1))
    pose, hyps = initialise_pose(batch, points_obj, normals_obj, np.ones(3), PoseInitConfig())
    assert np.linalg.norm(pose.t_world_obj - TRUE_POSE.t_world_obj) < 0.05
    assert yaw_error(pose.R_world_obj, TRUE_POSE.R_world_obj) < 10.0
    assert np.all(np.abs(pose.scale / TRUE_POSE.scale - 1) < 0.25)
    assert len(hyps) == 4 and hyps[0].cost <= min(h.cost for h in hyps)


def test_icp_that_slides_too_far_keeps_the_box_pose() -> None:
    # max_icp_shift = 0: any ICP motion counts as sliding, so every hypothesis keeps the
    # unaligned box of its yaw, scored at that box
    batch = prepare_observations(scene())
    points_obj, normals_obj = chair_surface(2000, np.random.default_rng(1))
    config = PoseInitConfig(max_icp_shift=0.0)
    _, hyps = initialise_pose(batch, points_obj, normals_obj, np.ones(3), config)
    for h in hyps:
        box = box_from_points(batch.points_world, h.yaw, batch.camera_centres, np.ones(3), config)
        np.testing.assert_allclose(h.pose.t_world_obj, box.t_world_obj)
        np.testing.assert_allclose(h.pose.scale, box.scale)
        assert 0.0 <= h.fitness <= 1.0 and np.isfinite(h.cost)
    free, _ = initialise_pose(batch, points_obj, normals_obj, np.ones(3), PoseInitConfig())
    assert np.linalg.norm(free.t_world_obj - TRUE_POSE.t_world_obj) < 0.05


def test_a_box_that_icp_turns_is_fitted_again_in_the_turned_frame() -> None:
    # a hypothesis 35 degrees off the object: its box spans the points' diagonal extents; ICP
    # turns it onto the object, and with the refit its box is fitted again in that frame
    batch = prepare_observations(scene())
    points_obj, normals_obj = chair_surface(2000, np.random.default_rng(1))
    start = 0.6 + math.radians(35.0)
    args = (batch.points_world, start, batch.camera_centres, np.ones(3), points_obj, normals_obj)
    off = PoseInitConfig(refit_turn_deg=None)
    box, pose, *_ = box_and_alignment(*args, off, 0.02)
    turn = math.degrees(abs(box_yaw(pose) - start))
    assert turn > 20.0 and yaw_error(pose.R_world_obj, TRUE_POSE.R_world_obj) < 10.0
    np.testing.assert_allclose(box.scale, box_from_points(
        batch.points_world, start, batch.camera_centres, np.ones(3), off).scale)
    on = PoseInitConfig(refit_turn_deg=10.0)
    refit_box, refit, *_ = box_and_alignment(*args, on, 0.02)
    assert box_yaw(refit_box) == pytest.approx(box_yaw(pose))
    assert yaw_error(refit.R_world_obj, TRUE_POSE.R_world_obj) < 10.0
    err_off = np.abs(np.log(pose.scale[:2] / TRUE_POSE.scale[:2])).mean()
    err_on = np.abs(np.log(refit.scale[:2] / TRUE_POSE.scale[:2])).mean()
    assert err_on < err_off - 0.05
    # a turn below the threshold leaves the hypothesis as it was
    still, same, *_ = box_and_alignment(*args, PoseInitConfig(refit_turn_deg=90.0), 0.02)
    np.testing.assert_allclose(same.scale, pose.scale)
    with pytest.raises(InputError):
        PoseInitConfig(refit_turn_deg=-1.0)


def test_mapper_initialise_recovers_pose_from_the_mean_shape() -> None:
    prior = tiny_prior()
    mapper = ObjectMapper(prior, MapperConfig(n_yaw_hypotheses=4))
    state = mapper.initialise(list(scene()), "a chair")
    pose = state.pose()
    assert np.linalg.norm(pose.t_world_obj - TRUE_POSE.t_world_obj) < 0.05
    assert yaw_error(pose.R_world_obj, TRUE_POSE.R_world_obj) < 10.0
    assert torch.allclose(state.z, prior.mean_latent("chair"))


def test_free_space_separates_the_mirrored_yaw() -> None:
    batch = prepare_observations(scene())
    points_obj, _ = chair_surface(1000, np.random.default_rng(2))
    right = free_space_violation(TRUE_POSE.to_world(points_obj), batch, 0.03)
    flipped = ObjectPose(TRUE_POSE.R_world_obj @ rot_z(math.pi), TRUE_POSE.t_world_obj,
                         TRUE_POSE.scale)
    wrong = free_space_violation(flipped.to_world(points_obj), batch, 0.03)
    assert right < 0.02 and wrong > right + 0.05


def test_one_sided_view_is_completed_away_from_the_camera() -> None:
    # a box seen from +x only: its x extent is invisible, the box must grow toward -x
    rng = np.random.default_rng(0)
    face = np.stack([np.full(500, 0.5), rng.uniform(-0.3, 0.3, 500), rng.uniform(0, 0.8, 500)], 1)
    cams = np.array([[3.0, 0.2, 1.0], [3.0, -0.2, 1.0]])
    pose = box_from_points(face, 0.0, cams, np.ones(3), PoseInitConfig(extent_percentile=0.0))
    assert pose.scale[0] == pytest.approx(0.3, abs=0.02)       # aspect of the seen y axis
    assert pose.t_world_obj[0] == pytest.approx(0.2, abs=0.02)  # near face stays at x = 0.5
    assert pose.scale[2] == pytest.approx(0.4, abs=0.02)


def test_a_slab_thinner_than_its_category_is_completed_away_from_the_cameras() -> None:
    # a sofa seen from behind at an angle that "sees" its side: the points are the back panel,
    # 10 cm thick, so the depth axis passes as seen; the typical depth says it is not
    rng = np.random.default_rng(0)
    back = np.stack([rng.uniform(0.4, 0.5, 800), rng.uniform(-1.0, 1.0, 800),
                     rng.uniform(0.0, 0.8, 800)], 1)
    cams = np.array([[2.5, 2.0, 1.2], [3.0, 1.6, 1.2]])
    typical = np.array([0.45, 1.0, 0.4])  # metric half-extents: depth, width, height
    off = PoseInitConfig(extent_percentile=0.0, thin_extent_ratio=None)
    on = PoseInitConfig(extent_percentile=0.0, thin_extent_ratio=0.35)
    thin = box_from_points(back, 0.0, cams, typical, off, typical)
    assert thin.scale[0] == pytest.approx(0.05, abs=0.01)
    box = box_from_points(back, 0.0, cams, typical, on, typical)
    assert box.scale[0] == pytest.approx(0.45, abs=0.03)         # completed to the category
    assert box.t_world_obj[0] + box.scale[0] == pytest.approx(0.5, abs=0.01)  # seen face kept
    assert box.scale[1] == pytest.approx(1.0, abs=0.01)
    # without metric typical sizes the rule cannot judge, and an object of a category that is
    # thin anyway (10 cm deep against a typical 24 cm) is kept as seen
    assert np.allclose(box_from_points(back, 0.0, cams, typical, on).scale, thin.scale)
    shelf = np.array([0.12, 1.0, 0.4])
    assert box_from_points(back, 0.0, cams, shelf, on, shelf).scale[0] == pytest.approx(0.05, abs=0.01)


def test_thin_axes_scale_the_typical_extent_by_the_box_height() -> None:
    from gom_graph.mapping.initialisation import thin_axes

    typical = np.array([0.45, 1.0, 0.4])
    assert thin_axes(np.array([0.1, 0.9]), 0.4, typical, 0.35) == [True, False]
    # a half-height sofa (a child's) 10 cm deep is in proportion
    assert thin_axes(np.array([0.1, 0.9]), 0.2, typical, 0.35) == [False, False]
    with pytest.raises(InputError, match="thin_extent_ratio"):
        PoseInitConfig(thin_extent_ratio=0.0)


def test_template_points_lie_on_the_decoded_surface() -> None:
    prior = tiny_prior()
    latent = prior.shape_model.denormalise(prior.mean_latent("chair"))
    points, normals = latent_surface_points(prior.shape_model.decoder, latent, 500, 24)
    assert points.shape == (500, 3) and normals.shape == (500, 3)
    assert np.percentile(np.abs(chair_sdf(points)), 90) < 0.1
    # normals point outward: a step along them increases the true sdf
    assert np.mean(chair_sdf(points + 0.05 * normals) > chair_sdf(points - 0.05 * normals)) > 0.8


def test_empty_mask_raises_input_error() -> None:
    obs = scene()[0]
    empty = ObjectObservation(obs.frame, np.zeros_like(obs.mask))
    with pytest.raises(InputError, match="empty"):
        prepare_observations([empty])
    with pytest.raises(InputError):
        prepare_observations([])


def test_no_valid_depth_raises_input_error() -> None:
    obs = scene()[0]
    frame = RGBDFrame(0, 0.0, obs.frame.colour, np.zeros_like(obs.frame.depth), INTRINSICS,
                      obs.frame.T_world_cam)
    with pytest.raises(InputError, match="no valid depth"):
        prepare_observations([ObjectObservation(frame, obs.mask)])


def test_observation_needs_a_camera_pose() -> None:
    obs = scene()[0]
    frame = RGBDFrame(0, 0.0, obs.frame.colour, obs.frame.depth, INTRINSICS, None)
    with pytest.raises(InputError, match="T_world_cam"):
        ObjectObservation(frame, obs.mask)


def test_typical_aspect_prefers_the_prior_hook_then_the_table() -> None:
    from gom_graph.mapping.initialisation import typical_aspect

    prior = tiny_prior()
    table = PoseInitConfig(category_half_extents={"chair": (0.3, 0.25, 0.4)})
    assert np.allclose(typical_aspect(prior, "a chair", PoseInitConfig()), 1.0)
    assert np.allclose(typical_aspect(prior, "a chair", table), (0.3, 0.25, 0.4))
    assert np.allclose(typical_aspect(prior, "an object", table), 1.0)

    class WithHook(GaussianTestPrior):
        def typical_half_extents(self, prompt: str):
            return (0.5, 0.2, 0.1) if "chair" in prompt else None

    hooked = WithHook(prior.shape_model.decoder, prior.means, prior.std)
    assert np.allclose(typical_aspect(hooked, "a chair", table), (0.5, 0.2, 0.1))
    assert np.allclose(typical_aspect(hooked, "a table", table), 1.0)


def test_prior_sizes_give_the_size_distributions_mean_after_the_table() -> None:
    from gom_graph.mapping.initialisation import typical_half_extents
    from gom_graph.prior.sizes import SizeDistribution

    class WithSizes(GaussianTestPrior):
        def size_distribution(self, prompt: str):
            if "chair" not in prompt:
                return None
            return SizeDistribution.fit(np.array([[0.2, 0.25, 0.4], [0.3, 0.25, 0.5]]))

    prior = tiny_prior()
    sized = WithSizes(prior.shape_model.decoder, prior.means, prior.std)
    on = PoseInitConfig(prior_sizes=True)
    assert typical_half_extents(sized, "a chair", PoseInitConfig(prior_sizes=False)) is None
    assert np.allclose(typical_half_extents(sized, "a chair", on),
                       sized.size_distribution("a chair").mean_m)
    assert typical_half_extents(sized, "a table", on) is None
    table = PoseInitConfig(prior_sizes=True, category_half_extents={"chair": (0.3, 0.25, 0.4)})
    assert np.allclose(typical_half_extents(sized, "a chair", table), (0.3, 0.25, 0.4))


def test_room_yaw_adds_four_hypotheses_square_to_the_walls() -> None:
    prior = tiny_prior()
    batch = prepare_observations(list(scene()), ObjectMapper(prior).config.observations)
    points, normals = chair_surface(800, np.random.default_rng(0))
    aspect = np.ones(3)
    plain = initialise_pose(batch, points, normals, aspect, PoseInitConfig(n_yaw_hypotheses=4))[1]
    walls = initialise_pose(batch, points, normals, aspect,
                            PoseInitConfig(n_yaw_hypotheses=4, room_yaw=0.6))[1]
    assert len(plain) == 4 and len(walls) == 8
    assert sum(abs(h.yaw % (np.pi / 2) - 0.6) < 1e-9 for h in walls) == 4
    best = walls[0]
    assert yaw_error(best.pose.R_world_obj, TRUE_POSE.R_world_obj) < 10.0


def test_floor_option_extends_the_box_down() -> None:
    rng = np.random.default_rng(0)
    top = np.stack([rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.3, 0.3, 500),
                    rng.uniform(0.5, 0.8, 500)], 1)
    cams = np.array([[3.0, 0.0, 1.0], [-3.0, 0.0, 1.0], [0.0, 3.0, 1.0], [0.0, -3.0, 1.0]])
    cfg = PoseInitConfig(extent_percentile=0.0, floor_z=0.0)
    pose = box_from_points(top, 0.0, cams, np.ones(3), cfg)
    assert pose.scale[2] == pytest.approx(0.4, abs=0.01)
    assert pose.t_world_obj[2] == pytest.approx(0.4, abs=0.01)


def test_floor_contact_keeps_the_bottom_of_a_box_far_above_the_floor() -> None:
    rng = np.random.default_rng(0)
    cams = np.array([[3.0, 0.0, 1.0], [-3.0, 0.0, 1.0], [0.0, 3.0, 1.0], [0.0, -3.0, 1.0]])
    cfg = PoseInitConfig(extent_percentile=0.0, floor_z=0.0, floor_contact=0.5)
    for bottom, expected_lo in [(0.4, 0.0), (0.8, 0.8)]:  # a table top's legs hidden; a box on a table
        points = np.stack([rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.3, 0.3, 500),
                           rng.uniform(bottom, bottom + 0.3, 500)], 1)
        pose = box_from_points(points, 0.0, cams, np.ones(3), cfg)
        assert pose.t_world_obj[2] - pose.scale[2] == pytest.approx(expected_lo, abs=0.01)


def test_seen_axes_tell_hidden_depth_from_visible_width() -> None:
    from gom_graph.mapping.initialisation import seen_axes

    front = np.array([[1.0, 0.05, 0.3], [0.95, -0.1, 0.3]])
    front /= np.linalg.norm(front, axis=1, keepdims=True)
    assert seen_axes(front, 0.25, 0.5) == [False, True]      # depth (x) hidden, width seen
    around = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    assert seen_axes(around, 0.25, 0.5) == [True, True]      # x seen from both sides, y faces
    oblique = np.array([[0.7, 0.7, 0.0]])
    assert seen_axes(oblique, 0.25, 0.5) == [True, True]     # two faces visible at 45 deg


def test_thin_axes_against_any_heading_use_the_smaller_typical_extent() -> None:
    from gom_graph.mapping.initialisation import thin_axes

    # a cabinet (typical half-extents 0.25 deep, 0.6 wide) whose box is a quarter turn off: its
    # 0.2 m half-depth lies along the axis meant for the width
    typical = np.array([0.6, 0.25, 0.5])
    assert thin_axes(np.array([0.2, 0.6]), 0.5, typical, 0.35) == [True, False]
    assert thin_axes(np.array([0.2, 0.6]), 0.5, typical, 0.35, any_heading=True) == [False, False]
    # a 5 cm slab is thin whatever the heading
    assert thin_axes(np.array([0.05, 0.6]), 0.5, typical, 0.35, any_heading=True) == [True, False]
