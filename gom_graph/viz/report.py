"""``gom-graph report``: PNG figures from output folders and benchmark tables.

- one figure per object: input views | no prior | GOM | ground truth, the three meshes rendered
  from the same virtual camera (open3d ``RaycastingScene``, Lambert shading, vertex colours);
- ``cd_vs_views.png``: Chamfer distance against the number of views, one line per method, from a
  benchmark CSV with the columns ``method``, ``n_views``, ``chamfer`` (metres).

Figures use matplotlib's object API (``Figure``), never pyplot's global state.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from gom_graph.errors import InputError
from gom_graph.io.atomic import atomic_output_dir
from gom_graph.io.outputs import OBJECTS_DIR, load_map

RENDER_SIZE = (256, 256)
BACKGROUND = np.array([1.0, 1.0, 1.0])
BENCH_COLUMNS = ("method", "n_views", "chamfer")


# ----------------------------------------------------------------------------- rendering
def look_at_camera(centre: np.ndarray, eye: np.ndarray, size: tuple[int, int] = RENDER_SIZE,
                   fov_deg: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics K and world-to-camera extrinsics of an OpenCV camera at ``eye`` looking at
    ``centre`` with the world z axis up."""
    forward = centre - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-6 else np.array([1.0, 0, 0])
    down = np.cross(forward, right)
    R_cam_world = np.stack([right, down, forward])
    T_cam_world = np.eye(4)
    T_cam_world[:3, :3] = R_cam_world
    T_cam_world[:3, 3] = -R_cam_world @ eye
    w, h = size
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return K, T_cam_world


def view_for_box(corners_world: np.ndarray, R_world_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and eye: in front of the object (its +x), to the left and above."""
    corners = np.asarray(corners_world)
    centre = corners.mean(0)
    radius = np.linalg.norm(corners - centre, axis=1).max()
    direction = np.asarray(R_world_obj) @ np.array([1.0, 0.6, 0.0]) + np.array([0, 0, 0.7])
    return centre, centre + 3.0 * radius * direction / np.linalg.norm(direction)


def render_mesh(mesh, K: np.ndarray, T_cam_world: np.ndarray,
                size: tuple[int, int] = RENDER_SIZE) -> np.ndarray:
    """H x W x 3 float image of ``mesh`` (Lambert-shaded vertex colours on white)."""
    import open3d as o3d

    w, h = size
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    faces = np.asarray(mesh.faces, dtype=np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(faces))
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(T_cam_world), w, h)
    hits = scene.cast_rays(rays)
    face_ids = hits["primitive_ids"].numpy().astype(np.int64)
    hit = np.isfinite(hits["t_hit"].numpy())
    normals = hits["primitive_normals"].numpy()
    directions = rays.numpy()[..., 3:]
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    shade = 0.35 + 0.65 * np.abs((normals * directions).sum(-1))
    image = np.tile(BACKGROUND, (h, w, 1))
    face_colours = _face_colours(mesh)
    image[hit] = face_colours[face_ids[hit]] * shade[hit][:, None]
    return np.clip(image, 0.0, 1.0)


def _face_colours(mesh) -> np.ndarray:
    colours = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    if colours is None or len(colours) != len(mesh.vertices):
        return np.full((len(mesh.faces), 3), 0.7)
    vertex_rgb = np.asarray(colours, dtype=np.float64)[:, :3] / 255.0
    return vertex_rgb[np.asarray(mesh.faces)].mean(1)


# ----------------------------------------------------------------------------- per object
def _load_mesh(path: Path):
    import trimesh

    if not path.is_file():
        return None
    try:
        return trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many types for corrupt files
        raise InputError(f"cannot read mesh {path}: {err}") from None


def _load_image(path: Path) -> np.ndarray | None:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")) if path.is_file() else None


def baseline_record(record: dict, baseline: dict | None) -> dict | None:
    """The baseline run's record of the same object: same ground-truth match when both runs
    have one (object ids are per-run track ids), else the same id."""
    candidates = (baseline or {}).get("objects", [])
    key = "ground_truth_id" if "ground_truth_id" in record else "id"
    return next((r for r in candidates if r.get(key) == record[key]), None)


def _panel(ax, image: np.ndarray | None, title: str) -> None:
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    if image is None:
        ax.text(0.5, 0.5, "n/a", ha="center", va="center", transform=ax.transAxes, color="grey")
    else:
        ax.imshow(image)


def _views_strip(run_dir: Path, record: dict) -> np.ndarray | None:
    images = [_load_image(run_dir / p) for p in record.get("files", {}).get("views", [])]
    images = [im for im in images if im is not None]
    if not images:
        return None
    height = min(im.shape[0] for im in images)
    from PIL import Image

    resized = [np.asarray(Image.fromarray(im).resize(
        (max(1, round(im.shape[1] * height / im.shape[0])), height))) for im in images]
    return np.concatenate(resized, axis=1)


def _mesh_render(run_dir: Path | None, record: dict | None, key: str, camera) -> np.ndarray | None:
    if run_dir is None or record is None or key not in record.get("files", {}):
        return None
    mesh = _load_mesh(run_dir / record["files"][key])
    return None if mesh is None or len(mesh.faces) == 0 else render_mesh(mesh, *camera)


def object_figure(run_dir: Path, record: dict, baseline_dir: Path | None,
                  baseline_record: dict | None) -> Figure:
    """input views | no prior | GOM | ground truth for one object."""
    pose = record["pose"]
    camera = look_at_camera(*view_for_box(np.array(record["box_corners_world"]), np.array(pose["R"])))
    panels = [
        (_views_strip(run_dir, record), "input views"),
        (_mesh_render(baseline_dir, baseline_record, "mesh_ply", camera), "no prior"),
        (_mesh_render(run_dir, record, "mesh_ply", camera), "GOM"),
        (_mesh_render(run_dir, record, "ground_truth_mesh", camera), "ground truth"),
    ]
    figure = Figure(figsize=(12, 3.2), dpi=100)
    for k, (image, title) in enumerate(panels):
        _panel(figure.add_subplot(1, 4, k + 1), image, title)
    cd = record.get("metrics", {}).get("chamfer")
    suffix = f", CD {100 * cd:.2f} cm" if cd is not None else ""
    figure.suptitle(f"object {record['id']}: {record['category']}{suffix}")
    figure.tight_layout()
    return figure


# ----------------------------------------------------------------------------- benchmark plot
def read_bench_csv(path: Path) -> dict[str, dict[int, list[float]]]:
    """``{method: {n_views: [chamfer, ...]}}`` from a benchmark CSV."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"benchmark table {path} does not exist")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in BENCH_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(f"{path} lacks the column(s) {', '.join(missing)}; "
                             f"expected {', '.join(BENCH_COLUMNS)}")
        table: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
        for line, row in enumerate(reader, start=2):
            try:
                table[row["method"]][int(row["n_views"])].append(float(row["chamfer"]))
            except (TypeError, ValueError):
                raise InputError(f"{path}:{line}: n_views and chamfer must be numbers") from None
    if not table:
        raise InputError(f"{path} has no rows")
    return table


def cd_vs_views_figure(table: dict[str, dict[int, list[float]]]) -> Figure:
    figure = Figure(figsize=(5, 3.5), dpi=120)
    ax = figure.add_subplot(1, 1, 1)
    for method, by_views in sorted(table.items()):
        views = sorted(by_views)
        means = [100 * np.mean(by_views[v]) for v in views]
        sems = [100 * np.std(by_views[v]) / np.sqrt(len(by_views[v])) for v in views]
        ax.errorbar(views, means, yerr=sems, marker="o", capsize=3, label=method)
    ax.set_xlabel("number of views")
    ax.set_ylabel("mean Chamfer distance (cm), ± s.e.")
    ax.grid(alpha=0.3)
    ax.legend()
    figure.tight_layout()
    return figure


# ----------------------------------------------------------------------------- entry
def _record_files(record: dict) -> list[str]:
    files = record.get("files", {})
    names = [v for k, v in files.items() if k != "views" and isinstance(v, str)]
    return names + list(files.get("views", []))


def check_run_files(run_dir: Path, document: dict) -> None:
    """InputError when a file that map.json lists (meshes, view crops) is missing, naming it."""
    objects = document.get("objects", [])
    if objects and not (run_dir / OBJECTS_DIR).is_dir():
        raise InputError(f"{run_dir / OBJECTS_DIR} is missing, but map.json lists {len(objects)} "
                         "object(s); the output folder is incomplete (copy the whole folder)")
    for record in objects:
        missing = [name for name in _record_files(record) if not (run_dir / name).is_file()]
        if missing:
            raise InputError(f"{run_dir / missing[0]} (object {record.get('id')}) is missing; "
                             "the output folder is incomplete")


def make_report(run_dir: Path, out_dir: Path, baseline: Path | None = None,
                bench_csv: Path | None = None, overwrite: bool = False) -> list[Path]:
    """Write the report's PNG figures into ``out_dir`` (atomically); returns their paths."""
    run_dir = Path(run_dir)
    baseline = Path(baseline) if baseline is not None else None
    document = load_map(run_dir)
    baseline_document = load_map(baseline) if baseline is not None else None
    table = read_bench_csv(bench_csv) if bench_csv is not None else None
    if not document.get("objects") and table is None:
        raise InputError(f"{run_dir} has 0 mapped objects: there is nothing to draw (pass "
                         "--bench for the CD-vs-views figure)")
    check_run_files(run_dir, document)
    if baseline is not None:
        check_run_files(baseline, baseline_document)
    names = []
    with atomic_output_dir(out_dir, overwrite) as staging:
        for record in document.get("objects", []):
            figure = object_figure(run_dir, record, baseline,
                                   baseline_record(record, baseline_document))
            name = f"object_{int(record['id']):03d}.png"
            figure.savefig(staging / name)
            names.append(name)
        if table is not None:
            cd_vs_views_figure(table).savefig(staging / "cd_vs_views.png")
            names.append("cd_vs_views.png")
    return [Path(out_dir) / n for n in names]
