"""Typed configuration of the upstream driver (``python -m upstream.run``), loaded from YAML.

``RunConfig`` nests the settings of every stage: the synthetic capture source
(``upstream.synthetic.SyntheticCaptureConfig``), the real-capture reader (``RealCaptureConfig``), the
detector (``DetectorConfig``), the parse stage (``upstream.parse.ParseConfig`` with its
``upstream.relations.RelationConfig``), the asset generator (``GeneratorConfig``), the placement episodes
(``EnvConfig``), composition (``ComposeConfig``) and scoring (``MetricsConfig``). Every field has a
default, so an empty YAML file is a valid config; an unknown key, a wrong type or an out-of-range value
raises ``RunConfigError`` naming the field. Imports pyyaml and the upstream stage configs.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

from upstream.detectors import GeometricDetector, OracleDetector
from upstream.errors import CaptureError, RunConfigError
from upstream.parse import ParseConfig
from upstream.relations import RelationConfig
from upstream.synthetic import SyntheticCaptureConfig

__all__ = ["RealCaptureConfig", "DetectorConfig", "GeneratorConfig", "EnvConfig", "ComposeConfig", "MetricsConfig",
           "RunConfig", "load_run_config", "config_from_dict", "config_to_dict"]


@dataclass
class RealCaptureConfig:
    """Reading a real capture folder (7-Scenes layout, ``upstream.capture.load_7scenes``).

    Attributes:
        step: keep every ``step``-th frame.
        max_frames: keep at most this many frames (None: all).
        downsample: integer depth/colour subsampling factor (intrinsics follow).
        up: the world's up vector; None reads ``gravity-direction.txt`` from the capture folder
            (up = -gravity) when it exists, else +z.
        voxel_m, max_points: fusion of the scene cloud.
    """

    step: int = 1
    max_frames: int | None = None
    downsample: int = 2
    up: tuple[float, float, float] | None = None
    voxel_m: float = 0.01
    max_points: int = 60_000


@dataclass
class DetectorConfig:
    """Which ``Detector`` finds the objects.

    Attributes:
        kind: ``"oracle"`` (synthetic ground truth with detector-like noise; needs a synthetic capture),
            ``"geometric"`` (clusters above support planes, depth only; any capture), or ``"auto"``
            (oracle on synthetic captures, geometric on real ones).
        oracle: keyword arguments of ``OracleDetector`` (noise, miss rate, false positives, seed ...).
        geometric: keyword arguments of ``GeometricDetector`` (plane tolerance, voxel, sizes ...).
    """

    kind: str = "auto"
    oracle: dict = field(default_factory=dict)
    geometric: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in ("auto", "oracle", "geometric"):
            raise RunConfigError(f"detector.kind: expected 'auto', 'oracle' or 'geometric', got {self.kind!r}")
        for name, cls, reserved in (("oracle", OracleDetector, {"objects", "instance_ids"}),
                                    ("geometric", GeometricDetector, set())):
            allowed = {f.name for f in dataclasses.fields(cls)} - reserved
            bad = set(getattr(self, name)) - allowed
            if bad:
                raise RunConfigError(f"detector.{name}: unknown keys {sorted(bad)} (allowed: {sorted(allowed)})")


@dataclass
class GeneratorConfig:
    """Which ``AssetGenerator`` makes the assets.

    Attributes:
        kind: ``"completion"`` (mirror-symmetric convex completion of the node's partial points) or
            ``"library"`` (a YCB member of the node's category, a unit box without one).
        library_index: which member of the category ``"library"`` takes.
        min_points: ``"completion"`` falls back to the unit box below this many points.
    """

    kind: str = "completion"
    library_index: int = 0
    min_points: int = 10

    def __post_init__(self) -> None:
        if self.kind not in ("completion", "library"):
            raise RunConfigError(f"generator.kind: expected 'completion' or 'library', got {self.kind!r}")


@dataclass
class EnvConfig:
    """The placement episode of each object (``gizmo_gym.env.GizmoPlacementEnv`` keyword arguments).

    Attributes:
        max_turns: turn budget (the paper's 12).
        num_views: main views rendered per turn (1-4).
        image_size: rendered image side (pixels); small keeps the CPU loop fast, the policies here
            (expert, noop) do not look at the images.
        ortho: also render the orthographic views.
        invalid_action: ``"terminate"`` or ``"reject"``.
        max_frames: views of the node kept in the task (the env shows ``num_views`` of them).
    """

    max_turns: int = 12
    num_views: int = 1
    image_size: int = 64
    ortho: bool = False
    invalid_action: str = "terminate"
    max_frames: int = 4

    def __post_init__(self) -> None:
        if not 1 <= self.num_views <= 4 or self.max_turns < 1 or self.image_size < 32 or self.max_frames < 1:
            raise RunConfigError("env: expected 1 <= num_views <= 4, max_turns >= 1, image_size >= 32, max_frames >= 1")
        if self.invalid_action not in ("terminate", "reject"):
            raise RunConfigError(f"env.invalid_action: expected 'terminate' or 'reject', got {self.invalid_action!r}")


@dataclass
class ComposeConfig:
    """Composition of the placed assets (``upstream.compose.compose_scene``).

    Attributes:
        snap: snap supported objects onto their supporters after placement.
        separate: push interpenetrating objects apart after placement.
        include_supports: also write recovered support surfaces (as boxes) into the scene file; they are
            never scored (the ground truth lists objects only).
    """

    snap: bool = False
    separate: bool = False
    include_supports: bool = True


@dataclass
class MetricsConfig:
    """Scoring against ground truth (``upstream.scene_metrics``).

    Attributes:
        scene_samples: surface samples of the composed and of the true scene (each).
        object_samples: surface samples per object for the object-level metrics and BBox IoU.
        scene_fscore_m: scene F-Score threshold (the paper's 0.1 m).
        fine_fscore_m: a second, tighter scene F-Score threshold reported as ``fscore_fine`` (not in the
            paper: at 0.1 m, cm-scale placement errors of table-top objects barely register).
        object_fscore: object F-Score threshold, in units of the true object's box diagonal.
        match_min_iou: a node matches a true object (for its target) only above this 3D IoU.
        seed: sampling seed.
    """

    scene_samples: int = 20_000
    object_samples: int = 2048
    scene_fscore_m: float = 0.1
    fine_fscore_m: float = 0.02
    object_fscore: float = 0.05
    match_min_iou: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.scene_samples < 16 or self.object_samples < 16:
            raise RunConfigError("metrics: scene_samples and object_samples must be >= 16")
        if not (self.scene_fscore_m > 0 and self.fine_fscore_m > 0 and self.object_fscore > 0):
            raise RunConfigError("metrics: F-Score thresholds must be > 0")


@dataclass
class RunConfig:
    """Everything ``python -m upstream.run`` needs besides ``--capture`` and ``--policy``.

    Attributes:
        name: label of the run (reports).
        scenes: synthetic scene indices run by ``--capture synthetic`` (``synthetic:I`` or ``synthetic:I-J``
            overrides them).
        synthetic: the synthetic capture source.
        real: reading real capture folders.
        detector: object discovery.
        parse: the parse stage (keyframes, grouping, consolidation, relations).
        generator: asset generation.
        env: the placement episodes.
        compose: scene composition.
        metrics: scoring.
        seed: seed of the expert policy and the env resets.
    """

    name: str = "upstream"
    scenes: tuple[int, ...] = (0,)
    synthetic: SyntheticCaptureConfig = field(default_factory=SyntheticCaptureConfig)
    real: RealCaptureConfig = field(default_factory=RealCaptureConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    parse: ParseConfig = field(default_factory=ParseConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    compose: ComposeConfig = field(default_factory=ComposeConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        self.scenes = tuple(int(s) for s in self.scenes)
        if not self.scenes or min(self.scenes) < 0:
            raise RunConfigError("scenes: expected a non-empty list of scene indices >= 0")
        if self.parse.keyframes not in ("geometry", "uniform"):
            raise RunConfigError(f"parse.keyframes: expected 'geometry' or 'uniform', got {self.parse.keyframes!r}")


_NESTED = {RunConfig, SyntheticCaptureConfig, RealCaptureConfig, DetectorConfig, ParseConfig, RelationConfig,
           GeneratorConfig, EnvConfig, ComposeConfig, MetricsConfig}


def config_from_dict(cls, data, where: str = "config"):
    """Build dataclass ``cls`` from a mapping; nested config dataclasses recurse, lists become tuples
    where the field is a tuple. Unknown keys and bad values raise ``RunConfigError`` naming the field."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RunConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise RunConfigError(f"{where}: unknown keys {unknown} (allowed: {sorted(names)})")
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        sub = next((c for c in _NESTED if hint is c), None)
        if sub is not None:
            kwargs[key] = config_from_dict(sub, value, f"{where}.{key}")
        elif isinstance(value, list) and "tuple" in str(hint).lower():
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    try:
        return cls(**kwargs)
    except RunConfigError:
        raise
    except (CaptureError, TypeError, ValueError) as err:
        raise RunConfigError(f"{where}: {err}") from None


def config_to_dict(cfg) -> dict:
    """Plain-Python form of a config (for the results file)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def load_run_config(path=None) -> RunConfig:
    """``RunConfig`` from a YAML file (None: the defaults)."""
    if path is None:
        return RunConfig()
    import yaml

    p = Path(path)
    if not p.is_file():
        raise RunConfigError(f"config: no file {p}")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as err:
        raise RunConfigError(f"config: {p} is not valid YAML ({err})") from None
    return config_from_dict(RunConfig, data, "config")
