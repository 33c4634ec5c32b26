"""The top-level run configuration, composed of the sections of the other modules.

A configuration is resolved in four layers, each overriding the one before:

1. the dataclass defaults below (and of each module's own config dataclass),
2. the packaged ``gom_graph/configs/default.yaml``,
3. a user YAML file (``--config FILE``),
4. command-line overrides ``--set section.key=value`` (the value is parsed as YAML, so
   ``--set mapper.iterations=50`` gives an int and ``--set dataset.options={stride: 2}`` a dict).

Every key is checked against the dataclass fields and every value against the field's type: an
unknown key or a wrong type is an InputError naming the key. The resolved configuration is
written into the output folder as ``config.yaml`` so a run can be repeated with ``--config``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from gom_graph.executor import ExecutorConfig
from gom_graph.errors import InputError
from gom_graph.graph.backend import BackendConfig
from gom_graph.graph.frontend import KeyframeConfig, KissICPConfig, Open3DRGBDConfig, StepNoiseConfig
from gom_graph.mapping.object_mapper import MapperConfig
from gom_graph.masks.base import MaskConfig

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "default.yaml"
DEMO_CONFIG = Path(__file__).parent / "configs" / "demo.yaml"


@dataclass
class DatasetConfig:
    """Which sequence loader reads the input and how."""

    format: str = "synthetic"
    """Loader name in ``registry.DATASETS`` (synthetic, tum, scannet)."""
    max_frames: int | None = None
    """Use only the first N frames (after ``stride``); None = all."""
    stride: int = 1
    """Use every stride-th frame."""
    options: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of the loader (e.g. ``depth_scale`` for tum)."""


    def __post_init__(self) -> None:
        if self.stride < 1:
            raise InputError(f"dataset.stride must be >= 1, got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"dataset.max_frames must be >= 1 or null, got {self.max_frames}")


@dataclass
class InputConfig:
    """Sanity filters applied to the loaded frames before mapping; each drop is logged."""

    min_mask_pixels: int = 50
    """Instance masks with fewer pixels are dropped from a frame (empty / one-pixel masks)."""
    min_views: int = 2
    """Objects seen in fewer frames (after the mask filter) are skipped; a lower value also
    lowers ``backend.association.min_frames`` to it (1 maps objects seen once)."""
    min_valid_depth_fraction: float = 0.05
    """Frames with a smaller fraction of valid (finite, positive) depth pixels are skipped."""
    max_bad_frame_fraction: float = 0.5
    """Unreadable frames are skipped, but more than this fraction of them is an error."""


@dataclass
class OdometryConfig:
    """Where the initial camera poses come from, and which frames become keyframes."""

    source: str = "ground-truth"
    """Pose source name in ``registry.POSE_SOURCES`` (kiss-icp, open3d-rgbd, ground-truth)."""
    kiss_icp: KissICPConfig = field(default_factory=KissICPConfig)
    """Settings of the kiss-icp source."""
    open3d_rgbd: Open3DRGBDConfig = field(default_factory=Open3DRGBDConfig)
    """Settings of the open3d RGB-D odometry source."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """Keyframe selection: only keyframes are mapped."""
    step_noise: StepNoiseConfig = field(default_factory=StepNoiseConfig)
    """How the uncertainty of each odometry step is estimated."""


@dataclass
class PriorConfig:
    """Which shape prior conditions the object shapes."""

    name: str = "bundled"
    """Prior name in ``registry.PRIORS`` (bundled, shap-e)."""
    prompts: dict[str, str] = field(default_factory=dict)
    """Text prompt per category; a category not listed is its own prompt."""
    options: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of the prior's factory."""


@dataclass
class OutputConfig:
    """What is written into the output folder besides map.json and the trajectory."""

    recording: bool = True
    """Write the rerun recording ``recording.rrd``."""
    view_crops: int = 3
    """Input-view crops saved per object (for ``gom-graph report``); 0 = none."""
    ground_truth_meshes: bool = True
    """Copy the matched ground-truth meshes next to the map (when the sequence has them)."""


@dataclass
class EvaluationConfig:
    """Metrics against ground truth, when the sequence has it."""

    enabled: bool = True
    """Compute metrics when ground truth is present."""
    num_samples: int = 5000
    """Surface samples per mesh for Chamfer distance and F-score."""
    fscore_tau: float = 0.05
    """F-score distance threshold, metres."""
    max_match_distance: float = 0.5
    """Mapped and ground-truth objects farther apart (box centres, metres) are not matched."""
    match_category: bool = True
    """Only objects of the same category are matched (false: any category, to score the
    masks alone)."""


@dataclass
class GomConfig:
    """A whole mapping run."""

    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    input: InputConfig = field(default_factory=InputConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)
    """Where the keyframes' instance masks come from (gom_graph.masks): dataset masks, a mask
    folder, or the geometric segmenter; and how unlabelled objects get their prompt."""
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    """Per-object shape and pose refinement (gom_graph.mapping.object_mapper.MapperConfig)."""
    mode: str = "joint"
    """Refinement mode of gom_graph.mapping.modes.MODES: joint (GOM), no-prior, ..."""
    backend: BackendConfig = field(default_factory=BackendConfig)
    """Factor graph and alternation (gom_graph.graph.backend.BackendConfig); its
    ``mapper_config`` is ignored: ``mapper`` above is used."""
    output: OutputConfig = field(default_factory=OutputConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    """Where the per-object refinement of each round runs: "local" (this process) or "ray"
    (gom_graph.executor; the graph solve always runs here)."""
    seed: int = 0
    """Seed of every random draw of the run."""


# ----------------------------------------------------------------------------- type checking
def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """``value`` checked (and gently converted) against the type hint ``hint``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any or hint is object:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, option, key)
            except InputError as err:
                errors.append(err)
        raise errors[0] if errors else InputError(f"config key '{key}' cannot be {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise InputError(f"config key '{key}' must be one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        return _from_dict(hint, value, key)
    if origin in (list, tuple) or hint in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"config key '{key}' must be a list, got {value!r}")
        item_hint = args[0] if args else Any
        items = [_coerce(v, item_hint, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin or hint) is tuple else items
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise InputError(f"config key '{key}' must be a mapping, got {value!r}")
        return dict(value)
    return _coerce_scalar(value, hint, key)


def _coerce_scalar(value: Any, hint: Any, key: str) -> Any:
    wrong = InputError(f"config key '{key}' must be {_type_name(hint)}, got {value!r}")
    if hint is bool:
        if not isinstance(value, bool):
            raise wrong
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise wrong
        return value
    if hint is Path:
        if not isinstance(value, (str, Path)):
            raise wrong
        return Path(value)
    return value


def _from_dict(cls: type, data: Any, where: str) -> Any:
    """An instance of the dataclass ``cls`` from ``data``; unknown keys are errors."""
    if data is None:
        return cls()
    if dataclasses.is_dataclass(data) and isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise InputError(f"config section '{where or 'top level'}' must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(map(str, data)) - set(names))
    if unknown:
        prefix = f"{where}." if where else ""
        raise InputError(f"unknown config key '{prefix}{unknown[0]}'; known keys"
                         f"{' in ' + where if where else ''}: {', '.join(names)}")
    kwargs = {k: _coerce(v, hints.get(k, Any), f"{where}.{k}" if where else k)
              for k, v in data.items()}
    try:
        return cls(**kwargs)
    except InputError:
        raise
    except (TypeError, ValueError) as err:
        raise InputError(f"invalid config section '{where}': {err}") from None


def config_from_dict(data: dict) -> GomConfig:
    """A GomConfig from a nested mapping (unknown keys and wrong types are InputErrors)."""
    return _from_dict(GomConfig, data, "")


# ----------------------------------------------------------------------------- dict <-> yaml
def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and callable(value.item):  # numpy / torch scalars
        return value.item()
    return value


def config_to_dict(config: GomConfig) -> dict:
    return _plain(config)


def config_to_yaml(config: GomConfig) -> str:
    return yaml.safe_dump(config_to_dict(config), sort_keys=False)


def _deep_merge(base: dict, update: dict) -> dict:
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def read_yaml(path: Path) -> dict:
    """A YAML mapping from ``path``, with clear errors for missing files and bad syntax."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise InputError(f"config file {path} is not UTF-8 text (byte {err.start}: "
                         f"{err.object[err.start:err.start + 1]!r}); save it as UTF-8") from None
    except OSError as err:
        raise InputError(f"cannot read config file {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise InputError(f"config file {path} is not valid YAML: {str(err).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"section.key=value"`` -> (["section", "key"], YAML-parsed value)."""
    key, sep, raw = text.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(p.strip() for p in parts):
        raise InputError(f"bad override '{text}': expected section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        raise InputError(f"bad override '{text}': the value is not valid YAML") from None
    return [p.strip() for p in parts], value


def apply_override(data: dict, text: str) -> dict:
    """``data`` with the override ``text`` applied (the result is validated later)."""
    parts, value = parse_override(text)
    update: Any = value
    for part in reversed(parts):
        update = {part: update}
    return _deep_merge(data, update)


# ----------------------------------------------------------------------------- limits
LIMITS: dict[str, tuple[float, float]] = {
    "dataset.max_frames": (1, 1_000_000),
    "input.min_mask_pixels": (0, 10_000_000),
    "input.min_views": (1, 100_000),
    "input.min_valid_depth_fraction": (0.0, 1.0),
    "input.max_bad_frame_fraction": (0.0, 1.0),
    "mapper.iterations": (0, 100_000),
    "mapper.rays_per_iteration": (1, 1_000_000),
    "mapper.points_per_iteration": (0, 1_000_000),
    "mapper.n_yaw_hypotheses": (1, 360),
    "mapper.mesh_resolution": (0, 512),
    "backend.rounds": (1, 1_000),
    "backend.refine_iterations": (0, 100_000),
    "backend.lm_max_iterations": (1, 100_000),
    "backend.mesh_resolution": (0, 512),
    "output.view_crops": (0, 100),
    "evaluation.num_samples": (1, 10_000_000),
    "evaluation.fscore_tau": (1e-6, 100.0),
    "evaluation.max_match_distance": (0.0, 1_000.0),
    "seed": (0, 2**32 - 1),
    "mapper.lr": (0.0, 100.0),
    "mapper.translation_lr": (0.0, 100.0),
    "mapper.rotation_lr": (0.0, 100.0),
    "mapper.scale_lr": (0.0, 100.0),
    "mapper.prior_lr": (0.0, 100.0),
    "mapper.prior_every": (1, 100_000),
    "mapper.prior_k": (1, 1_000),
    "mapper.mask_fraction": (0.0, 1.0),
    "mapper.band_pixels": (0, 1_000),
    "mapper.depth_weight": (0.0, 1e6),
    "mapper.colour_weight": (0.0, 1e6),
    "mapper.silhouette_weight": (0.0, 1e6),
    "mapper.miss_weight": (0.0, 1e6),
    "mapper.points_weight": (0.0, 1e6),
    "mapper.depth_sigma": (1e-9, 1e6),
    "mapper.colour_sigma": (1e-9, 1e6),
    "mapper.point_sigma": (1e-9, 1e6),
    "mapper.huber_delta": (1e-9, 1e6),
    "backend.association.min_frames": (1, 100_000),
    "backend.gauge_sigma": (1e-12, 1e6),
    "executor.num_cpus": (1, 100_000),
    "executor.num_workers": (1, 100_000),
    "executor.max_retries": (0, 100),
    "executor.local_max_retries": (0, 100),
}
"""Inclusive [low, high] range of numeric config values: a run outside them is a typo or would
not finish (``mapper.iterations = 1e9`` is years of CPU time), so it is refused up front."""


def _value_at(config: Any, key: str) -> Any:
    value = config
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _number(value: float) -> str:
    return f"{value:,}".replace(",", "_") if isinstance(value, int) else f"{value:g}"


def check_limits(config: Any, limits: dict[str, tuple[float, float]] = LIMITS) -> None:
    """InputError naming the key and its range when a value of ``config`` is out of bounds."""
    for key, (low, high) in limits.items():
        value = _value_at(config, key)
        if value is None:
            continue
        if not low <= value <= high:
            raise InputError(f"config key '{key}' must lie in [{_number(low)}, {_number(high)}], "
                             f"got {_number(value)}")


def load_config(path: Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                layers: tuple[Path, ...] = (DEFAULT_CONFIG,)) -> GomConfig:
    """Resolve defaults, the YAML ``layers``, the user file ``path`` and ``overrides``, in order,
    and check every numeric value against ``LIMITS``."""
    config = load_section(GomConfig, path, overrides, layers)
    check_limits(config)
    return config


def load_section(cls: type, path: Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                 layers: tuple[Path, ...] = ()) -> Any:
    """Any config dataclass ``cls`` resolved like ``load_config`` (defaults, YAML, --set)."""
    data = _plain(cls())
    for layer in (*layers, path):
        if layer is not None:
            data = _deep_merge(data, read_yaml(layer))
    for text in overrides:
        data = apply_override(data, text)
    return _from_dict(cls, data, "")


def with_overrides(config: Any, overrides: list[str] | tuple[str, ...]) -> Any:
    """A copy of the config dataclass ``config`` with ``key.sub=value`` overrides applied and
    validated as ``--set`` is (e.g. a ``MapperConfig`` with ``hypotheses.n_candidates=4``)."""
    data = _plain(config)
    for text in overrides:
        data = apply_override(data, text)
    return _from_dict(type(config), data, "")


def load_train_prior_config(path: Path | None = None, overrides: list[str] | tuple[str, ...] = ()
                            ) -> Any:
    """``gom_graph.prior.training.BundledTrainConfig`` resolved like ``load_config``, with its
    ``decoder`` section typed as ``gom_graph.shape.training.TrainConfig`` (so that
    ``--set decoder.iterations=300`` is checked like any other key)."""
    from gom_graph.prior.training import BundledTrainConfig, PriorTrainConfig
    from gom_graph.shape.training import TrainConfig as DecoderTrainConfig

    # Built with real (not string) annotations, as the classes are local to this function.
    TrainPriorSections = dataclasses.make_dataclass("TrainPriorSections", [
        ("decoder", DecoderTrainConfig, field(default_factory=DecoderTrainConfig)),
        ("prior", PriorTrainConfig, field(default_factory=PriorTrainConfig)),
        ("output_dir", Path, field(default=BundledTrainConfig.output_dir)),
    ])
    sections = load_section(TrainPriorSections, path, overrides)
    return BundledTrainConfig(decoder=sections.decoder, prior=sections.prior,
                              output_dir=sections.output_dir)
