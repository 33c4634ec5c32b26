"""The top-level run configuration, composed of the sections of the other modules.

A configuration is resolved in four layers, each overriding the one before:

1. the dataclass defaults below (and of each module's own config dataclass),
2. the packaged ``gom_graph/configs/default.yaml``,
3. a user YAML file (``--config FILE``),
4. command-line overrides ``--set section.key=value`` (the value is parsed as YAML, so
   ``--set mapper.iterations=50`` gives an int and ``--set dataset.options={stride: 2}`` a dict).

pydantic checks every key against the dataclass fields and every value against the field's
type (``STRICT``): an unknown key or a wrong type is an InputError naming the dotted key, what
was expected and what was given. A section left empty in a YAML layer (``mapper:`` with nothing
under it) keeps what the layers below gave it. The sections stay plain dataclasses. The resolved
configuration is written into the output folder as ``config.yaml`` so a run can be repeated with
``--config``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pydantic
import yaml

from gom_graph.executor import ExecutorConfig
from gom_graph.errors import InputError
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.mapping.object_mapper import MapperConfig
from gom_graph.masks.config import MaskConfig
from gom_graph.odometry.config import OdometryConfig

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
class FloorConfig:
    """The floor the objects stand on, for the mapper's box initialisation
    (``mapper.icp.floor_z``): boxes whose observed bottom is near it are extended down to it,
    since the lower part of an object is often hidden behind what stands in front."""

    estimate: bool = True
    """Fit the floor to the keyframes' points (the lowest horizontal plane larger than any
    object, as the geometric masks find it; world z up) when ``mapper.icp.floor_z`` is not
    set. No such plane: no floor, logged."""
    contact: float = 0.5
    """Boxes whose observed bottom is at most this far (metres) above the estimated floor are
    extended to it (``mapper.icp.floor_contact``); higher ones (on a table) keep their own."""
    walls: bool = False
    """Also estimate the room's direction (``masks.geometric.wall_yaw``: the vertical surfaces'
    dominant yaw, modulo 90 degrees) and give it to the ICP as ``mapper.icp.room_yaw``: its
    yaw hypotheses then include the four directions square to the walls. Off by default: on
    the synthetic scenes it found 2 more objects of 73 but lowered the mean box IoU of the
    matched ones (0.708 -> 0.682; benchmarks/RESULTS.md, "Yaw hypotheses square to the
    walls"). None found: none added, logged."""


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
    floor: FloorConfig = field(default_factory=FloorConfig)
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
    """Factor graph and alternation (gom_graph.graph.backend_config.BackendConfig)."""
    output: OutputConfig = field(default_factory=OutputConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    """Where the per-object refinement of each round runs: "local" (this process) or "ray"
    (gom_graph.executor; the graph solve always runs here)."""
    seed: int = 0
    """Seed of every random draw of the run."""


# ----------------------------------------------------------------------------- validation
STRICT = pydantic.ConfigDict(extra="forbid", strict=True)
"""pydantic's rules for every config section (nested sections inherit them): an unknown key is
an error, and values are validated in strict JSON mode, as YAML values are JSON values. An int
is a valid float and a list a valid tuple, a string a valid Path, ``null`` a valid optional
value; a string is no number, and a bool is no int."""

_EXPECTED = {
    "int_type": "int", "int_parsing": "int", "int_from_float": "int", "float_type": "float",
    "float_parsing": "float", "bool_type": "bool", "bool_parsing": "bool", "string_type": "str",
    "list_type": "a list", "tuple_type": "a list", "dict_type": "a mapping",
    "path_type": "a path (string)",
}
"""What a pydantic error type expects, in the words of the config errors."""


@functools.lru_cache(maxsize=32)
def _document(cls: type) -> type[pydantic.BaseModel]:
    """A pydantic model with the one field ``section`` of the config dataclass ``cls``, which
    carries ``STRICT`` down to every nested dataclass."""
    return pydantic.create_model(f"{cls.__name__}Document", __config__=STRICT, section=(cls, ...))


def _dotted(loc: tuple) -> str:
    """``("mapper", "icp", "icp_thresholds", 1)`` -> ``"mapper.icp.icp_thresholds[1]"``."""
    key = ""
    for part in loc:
        key += f"[{part}]" if isinstance(part, int) else (f".{part}" if key else str(part))
    return key


def _section_type(cls: type, path: tuple) -> type:
    """The config dataclass at the nested section ``path`` of ``cls``."""
    for part in path:
        hint = typing.get_type_hints(cls)[part]
        cls = next(a for a in (hint, *typing.get_args(hint)) if dataclasses.is_dataclass(a))
    return cls


def _input_error(cls: type, error: pydantic.ValidationError) -> InputError:
    """The first problem pydantic found, as an InputError naming the dotted key."""
    problems = error.errors(include_url=False)
    first, more = problems[0], len(problems) - 1
    loc, kind, given = first["loc"][1:], first["type"], first.get("input")
    cause = first.get("ctx", {}).get("error")
    key = _dotted(loc)
    if isinstance(cause, InputError):  # a section's own check (its __post_init__)
        return cause
    if kind == "unexpected_keyword_argument":
        where = _dotted(loc[:-1])
        known = [f.name for f in dataclasses.fields(_section_type(cls, loc[:-1])) if f.init]
        message = (f"unknown config key '{key}'; known keys{' in ' + where if where else ''}: "
                   f"{', '.join(known)}")
    elif kind == "missing" and loc and isinstance(loc[-1], int):  # a fixed-length tuple
        message = f"config key '{_dotted(loc[:-1])}' has too few items, got {given!r}"
    elif kind in ("dataclass_type", "dataclass_exact_type"):
        message = f"config section '{key or 'top level'}' must be a mapping, got {given!r}"
    elif kind == "value_error":
        message = f"invalid config section '{key or 'top level'}': {cause or first['msg']}"
    elif kind in _EXPECTED:
        message = f"config key '{key}' must be {_EXPECTED[kind]}, got {given!r}"
    else:
        message = f"config key '{key}': {first['msg'][:1].lower()}{first['msg'][1:]}, got {given!r}"
    return InputError(message + (f" (and {more} more problem{'s' * (more > 1)})" if more else ""))


def _validated(cls: type, data: Any) -> Any:
    """An instance of the config dataclass ``cls`` from the nested mapping ``data`` (plain YAML
    values), validated by pydantic: unknown keys and wrong types are InputErrors."""
    if not isinstance(data, dict):
        raise InputError(f"config section 'top level' must be a mapping, got {data!r}")
    try:
        text = json.dumps({"section": data}, default=str)  # YAML dates etc. are strings here
        return _document(cls).model_validate_json(text).section
    except pydantic.ValidationError as err:
        raise _input_error(cls, err) from None
    except InputError:
        raise
    except (TypeError, ValueError) as err:
        raise InputError(f"invalid config: {err}") from None


def config_from_dict(data: dict) -> GomConfig:
    """A GomConfig from a nested mapping (unknown keys and wrong types are InputErrors)."""
    return _validated(GomConfig, data)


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
    """``base`` updated by ``update``, mappings merged key by key; an empty (null) value over a
    mapping keeps the mapping (a YAML section with nothing under it)."""
    merged = dict(base)
    for key, value in update.items():
        if value is None and isinstance(merged.get(key), dict):
            continue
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
    "mapper.prior_lr_unconditional": (0.0, 100.0),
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
    "executor.sequence_threads": (1, 1_024),
    "executor.open3d_threads": (1, 1_024),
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
    return _validated(cls, data)


def with_overrides(config: Any, overrides: list[str] | tuple[str, ...]) -> Any:
    """A copy of the config dataclass ``config`` with ``key.sub=value`` overrides applied and
    validated as ``--set`` is (e.g. a ``MapperConfig`` with ``hypotheses.n_candidates=4``)."""
    data = _plain(config)
    for text in overrides:
        data = apply_override(data, text)
    return _validated(type(config), data)


def load_train_prior_config(path: Path | None = None, overrides: list[str] | tuple[str, ...] = ()
                            ) -> Any:
    """``gom_graph.prior.training.BundledTrainConfig`` resolved like ``load_config``, with its
    ``decoder`` section typed as ``gom_graph.shape.training.TrainConfig`` (so that
    ``--set decoder.iterations=300`` is checked like any other key)."""
    from gom_graph.prior.training import BundledTrainConfig, PriorTrainConfig
    from gom_graph.shape.training import RefitConfig
    from gom_graph.shape.training import TrainConfig as DecoderTrainConfig

    # Built with real (not string) annotations, as the classes are local to this function.
    TrainPriorSections = dataclasses.make_dataclass("TrainPriorSections", [
        ("decoder", DecoderTrainConfig, field(default_factory=DecoderTrainConfig)),
        ("prior", PriorTrainConfig, field(default_factory=PriorTrainConfig)),
        ("refit", RefitConfig | None, field(default=BundledTrainConfig.refit)),
        ("output_dir", Path | None, field(default=BundledTrainConfig.output_dir)),
    ])
    sections = load_section(TrainPriorSections, path, overrides)
    return BundledTrainConfig(decoder=sections.decoder, prior=sections.prior,
                              refit=sections.refit, output_dir=sections.output_dir)
