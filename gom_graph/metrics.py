"""Evaluation metrics: shape (Chamfer, F-score, volumetric IoU), boxes (3D IoU), trajectories
(ATE, RPE). Everything is in world coordinates and metres.

Definitions, stated exactly because papers differ:

- Chamfer distance (``chamfer_distance``): ``N`` points are sampled uniformly (by area) on each
  mesh surface with a fixed seed; with ``d(p, Q)`` the Euclidean distance from ``p`` to its
  nearest neighbour in ``Q`` (scipy ``cKDTree``),
  ``CD = 0.5 * (mean_{p in P} d(p, Q) + mean_{q in Q} d(q, P))``: the mean of the two directed
  mean nearest-neighbour distances, NOT squared, in metres. Two identical meshes give a small
  positive value (the sampling floor, ~0.5 x the mean sample spacing); two unit spheres offset by
  a small ``d`` give ~``d / 2`` (the surface distance averages ``d |cos(theta)|``).
- F-score at ``tau`` (default 5 cm): precision = fraction of predicted samples within ``tau`` of
  the reference samples, recall = fraction of reference samples within ``tau`` of the predicted
  ones, ``F = 2 P R / (P + R)`` (0 when both are 0).
- Box IoU: boxes are ``ObjectPose`` (the cube [-1, 1]^3 mapped by the pose).
  ``box_iou_aabb`` takes the world axis-aligned bounding box of each oriented box (as the GOM
  paper does) and returns the IoU of those. ``box_iou_oriented`` is the exact IoU of the oriented
  boxes: when both boxes rotate about the world z axis only it clips the two footprint
  rectangles (Sutherland-Hodgman) and multiplies by the z overlap; otherwise it intersects the
  twelve half-spaces of the two boxes (scipy ``HalfspaceIntersection``, interior point from a
  Chebyshev-centre linear program) and takes the volume of the convex hull. Both paths are exact.
- Volumetric mesh IoU: occupancy on a regular grid over the union of the two bounding boxes,
  inside/outside from ray-crossing parity (open3d ``RaycastingScene.compute_occupancy``; meshes
  must be watertight), IoU = |A and B| / |A or B| over grid cells.
- ATE: positions of the estimate are aligned to the reference with Umeyama's closed form
  (SE(3) or Sim(3)); ATE is the RMSE of the remaining position errors.
- RPE at frame delta ``k``: ``E_i = (Q_i^-1 Q_{i+k})^-1 (P_i^-1 P_{i+k})`` for reference ``Q`` and
  estimate ``P``; translation error ``|t(E_i)|`` (m), rotation error ``angle(R(E_i))`` (deg).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, HalfspaceIntersection, cKDTree

from gom_graph.errors import InputError
from gom_graph.geometry import so3_log, yaw_of
from gom_graph.types import ObjectPose

DEFAULT_NUM_SAMPLES = 10_000
DEFAULT_FSCORE_TAU = 0.05


# ----------------------------------------------------------------------------- surfaces
def sample_surface(mesh_or_points, num_samples: int = DEFAULT_NUM_SAMPLES,
                   seed: int = 0) -> np.ndarray:
    """``num_samples`` area-uniform surface points of a trimesh (or an N x 3 array as is)."""
    if isinstance(mesh_or_points, np.ndarray):
        points = np.asarray(mesh_or_points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise InputError(f"expected a non-empty N x 3 point array, got {points.shape}")
        return points
    import trimesh

    if not isinstance(mesh_or_points, trimesh.Trimesh) or len(mesh_or_points.faces) == 0:
        raise InputError(f"expected a non-empty trimesh.Trimesh, got {type(mesh_or_points)}")
    points, _ = trimesh.sample.sample_surface(mesh_or_points, num_samples, seed=seed)
    return np.asarray(points, dtype=np.float64)


def _directed_distances(points_from: np.ndarray, points_to: np.ndarray) -> np.ndarray:
    distances, _ = cKDTree(points_to).query(points_from, k=1)
    return distances


@dataclass(frozen=True)
class ChamferParts:
    """The samples behind a Chamfer distance and their nearest-neighbour distances (m)."""

    pred_points: np.ndarray
    """(N, 3) samples of the predicted surface."""
    pred_to_ref: np.ndarray
    """(N,) distance of each predicted sample to the reference samples (accuracy)."""
    ref_points: np.ndarray
    """(M, 3) samples of the reference surface."""
    ref_to_pred: np.ndarray
    """(M,) distance of each reference sample to the predicted samples (completeness)."""

    @property
    def chamfer(self) -> float:
        return float(0.5 * (self.pred_to_ref.mean() + self.ref_to_pred.mean()))


def chamfer_parts(pred, ref, num_samples: int = DEFAULT_NUM_SAMPLES,
                  seed: int = 0) -> ChamferParts:
    """Both directions of ``chamfer_distance``, sample by sample (the same samples and seeds),
    to see where on either surface the distance comes from."""
    p = sample_surface(pred, num_samples, seed)
    q = sample_surface(ref, num_samples, seed + 1)
    return ChamferParts(p, _directed_distances(p, q), q, _directed_distances(q, p))


def chamfer_distance(pred, ref, num_samples: int = DEFAULT_NUM_SAMPLES, seed: int = 0) -> float:
    """Mean of the two directed mean nearest-neighbour distances (m, not squared)."""
    return chamfer_parts(pred, ref, num_samples, seed).chamfer


@dataclass(frozen=True)
class FScore:
    precision: float
    recall: float
    fscore: float
    tau: float
    """Distance threshold in metres."""


def fscore(pred, ref, tau: float = DEFAULT_FSCORE_TAU, num_samples: int = DEFAULT_NUM_SAMPLES,
           seed: int = 0) -> FScore:
    """F-score at ``tau`` between surface samples of ``pred`` and ``ref``."""
    if tau <= 0:
        raise InputError(f"F-score threshold must be positive, got {tau}")
    p = sample_surface(pred, num_samples, seed)
    q = sample_surface(ref, num_samples, seed + 1)
    precision = float((_directed_distances(p, q) < tau).mean())
    recall = float((_directed_distances(q, p) < tau).mean())
    total = precision + recall
    f = 0.0 if total == 0 else 2 * precision * recall / total
    return FScore(precision, recall, f, tau)


# ----------------------------------------------------------------------------- boxes
def box_volume(box: ObjectPose) -> float:
    return float(8.0 * np.prod(box.scale))


def world_aabb(box: ObjectPose) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) corners of the world axis-aligned box around an oriented box."""
    corners = box.box_corners()
    return corners.min(0), corners.max(0)


def _aabb_iou(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> float:
    overlap = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0.0, None)
    inter = float(np.prod(overlap))
    union = float(np.prod(hi_a - lo_a) + np.prod(hi_b - lo_b) - inter)
    return inter / union if union > 0 else 0.0


def box_iou_aabb(a: ObjectPose, b: ObjectPose) -> float:
    """IoU of the world AABBs of two oriented boxes (the GOM paper's 3D IoU)."""
    return _aabb_iou(*world_aabb(a), *world_aabb(b))


def signed_yaw_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Heading (degrees, -180..180) about the world z axis that turns ``R_est`` onto ``R_true``
    (``R_est^T R_true``): the signed yaw error of an upright object."""
    return float(np.degrees(yaw_of(np.asarray(R_est).T @ np.asarray(R_true))))


def yaw_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Absolute difference (degrees, 0..180) of the headings about the world z axis of two
    rotations: the yaw error of an upright object, no symmetry taken into account."""
    return abs(signed_yaw_error_deg(R_est, R_true))


def _is_yaw_only(box: ObjectPose, tol: float = 1e-6) -> bool:
    return abs(abs(box.R_world_obj[2, 2]) - 1.0) < tol


def _footprint(box: ObjectPose) -> np.ndarray:
    """Counter-clockwise 4 x 2 footprint of a yaw-only box."""
    sx, sy = box.scale[0], box.scale[1]
    square = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * [sx, sy, 0]
    xy = (square @ box.R_world_obj.T + box.t_world_obj)[:, :2]
    return xy if _polygon_area(xy) > 0 else xy[::-1]


def _polygon_area(poly: np.ndarray) -> float:
    """Signed area (positive when counter-clockwise)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def clip_polygon(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: ``subject`` clipped by the convex counter-clockwise ``clip``."""
    output = [p for p in subject]
    for i in range(len(clip)):
        if not output:
            break
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a

        def side(p: np.ndarray) -> float:
            return edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0])

        inputs, output = output, []
        for j, cur in enumerate(inputs):
            prev = inputs[j - 1]
            s_cur, s_prev = side(cur), side(prev)
            if s_cur >= 0:
                if s_prev < 0:
                    output.append(prev + (cur - prev) * (s_prev / (s_prev - s_cur)))
                output.append(cur)
            elif s_prev >= 0:
                output.append(prev + (cur - prev) * (s_prev / (s_prev - s_cur)))
    return np.array(output).reshape(-1, 2)


def _z_range(box: ObjectPose) -> tuple[float, float]:
    z = box.box_corners()[:, 2]
    return float(z.min()), float(z.max())


def _yaw_intersection_volume(a: ObjectPose, b: ObjectPose) -> float:
    (za0, za1), (zb0, zb1) = _z_range(a), _z_range(b)
    dz = max(0.0, min(za1, zb1) - max(za0, zb0))
    if dz == 0.0:
        return 0.0
    return abs(_polygon_area(clip_polygon(_footprint(a), _footprint(b)))) * dz


def _halfspaces(box: ObjectPose) -> np.ndarray:
    """Rows [n, -offset] with n.x - offset <= 0 inside (scipy's A x + b <= 0 form)."""
    rows = []
    for axis in range(3):
        n = box.R_world_obj[:, axis]
        c = float(n @ box.t_world_obj)
        rows.append(np.r_[n, -(c + box.scale[axis])])
        rows.append(np.r_[-n, c - box.scale[axis]])
    return np.array(rows)


def _general_intersection_volume(a: ObjectPose, b: ObjectPose) -> float:
    from scipy.optimize import linprog

    hs = np.vstack([_halfspaces(a), _halfspaces(b)])
    normals, offsets = hs[:, :3], hs[:, 3]
    # Chebyshev centre: maximise r subject to n.x + r |n| <= -offset.
    A = np.c_[normals, np.linalg.norm(normals, axis=1)]
    res = linprog(c=[0, 0, 0, -1], A_ub=A, b_ub=-offsets, bounds=[(None, None)] * 3 + [(0, None)])
    if not res.success or res.x[3] < 1e-9:
        return 0.0
    vertices = HalfspaceIntersection(hs, res.x[:3]).intersections
    return float(ConvexHull(vertices).volume)


def box_intersection_volume(a: ObjectPose, b: ObjectPose) -> float:
    """Exact intersection volume (m^3) of two oriented boxes."""
    if _is_yaw_only(a) and _is_yaw_only(b):
        return _yaw_intersection_volume(a, b)
    return _general_intersection_volume(a, b)


def box_iou_oriented(a: ObjectPose, b: ObjectPose) -> float:
    """Exact IoU of two oriented boxes."""
    inter = box_intersection_volume(a, b)
    union = box_volume(a) + box_volume(b) - inter
    return inter / union if union > 0 else 0.0


# ----------------------------------------------------------------------------- volumes
def _occupancy(mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32))).numpy() > 0.5


def volumetric_iou(pred, ref, resolution: int = 64) -> float:
    """IoU of the occupancy of two watertight trimeshes on a ``resolution``^3 grid."""
    for name, mesh in (("pred", pred), ("ref", ref)):
        if len(getattr(mesh, "faces", [])) == 0:
            raise InputError(f"volumetric IoU: {name} mesh is empty")
    lo = np.minimum(pred.bounds[0], ref.bounds[0])
    hi = np.maximum(pred.bounds[1], ref.bounds[1])
    axes = [lo[i] + (np.arange(resolution) + 0.5) * (hi[i] - lo[i]) / resolution for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    occ_a, occ_b = _occupancy(pred, grid), _occupancy(ref, grid)
    union = np.count_nonzero(occ_a | occ_b)
    return float(np.count_nonzero(occ_a & occ_b) / union) if union else 0.0


# ----------------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class Similarity:
    """``x -> scale * R @ x + t``."""

    R: np.ndarray
    t: np.ndarray
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * points @ self.R.T + self.t


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> Similarity:
    """Least-squares ``target ~ s R source + t`` (Umeyama 1991) for N x 3 point pairs."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise InputError(f"umeyama: shapes {source.shape} and {target.shape} must be equal N x 3")
    if len(source) < 3:
        raise InputError(f"umeyama needs at least 3 points, got {len(source)}")
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(source)
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    return Similarity(R, mu_t - scale * R @ mu_s, scale)


def _positions(poses) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        return arr[:, :3, 3]
    if arr.ndim == 2 and arr.shape[1] == 3:
        return arr
    raise InputError(f"expected K x 4 x 4 poses or K x 3 positions, got {arr.shape}")


@dataclass(frozen=True)
class ATEResult:
    rmse: float
    """Root mean square position error after alignment (m)."""
    mean: float
    median: float
    max: float
    alignment: Similarity
    """Transform applied to the estimate."""


def ate(estimate, reference, with_scale: bool = False, align: bool = True) -> ATEResult:
    """Absolute trajectory error of K poses (4x4) or positions (3) against the reference."""
    p, q = _positions(estimate), _positions(reference)
    if p.shape != q.shape:
        raise InputError(f"ATE: {len(p)} estimated vs {len(q)} reference poses")
    sim = umeyama(p, q, with_scale) if align else Similarity(np.eye(3), np.zeros(3), 1.0)
    err = np.linalg.norm(sim.apply(p) - q, axis=1)
    return ATEResult(float(np.sqrt((err ** 2).mean())), float(err.mean()), float(np.median(err)),
                     float(err.max()), sim)


@dataclass(frozen=True)
class RPEResult:
    delta: int
    """Frame offset of the compared pairs."""
    trans_rmse: float
    """m."""
    trans_mean: float
    rot_rmse_deg: float
    rot_mean_deg: float


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of ``T_true^-1 T_est`` (4 x 4 poses)."""
    E = np.linalg.inv(np.asarray(T_true, float)) @ np.asarray(T_est, float)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def rpe(estimate, reference, delta: int = 1) -> RPEResult:
    """Relative pose error over frame pairs ``(i, i + delta)`` of K x 4 x 4 trajectories."""
    P, Q = np.asarray(estimate, float), np.asarray(reference, float)
    if P.shape != Q.shape or P.ndim != 3 or P.shape[1:] != (4, 4):
        raise InputError(f"RPE: trajectories must both be K x 4 x 4, got {P.shape}, {Q.shape}")
    if not 1 <= delta < len(P):
        raise InputError(f"RPE: delta {delta} must be in [1, {len(P) - 1}]")
    errors = [pose_error(np.linalg.inv(P[i]) @ P[i + delta], np.linalg.inv(Q[i]) @ Q[i + delta])
              for i in range(len(P) - delta)]
    trans, rots = np.array(errors).T
    return RPEResult(delta, float(np.sqrt((trans ** 2).mean())), float(trans.mean()),
                     float(np.sqrt((rots ** 2).mean())), float(rots.mean()))
