"""Typed configuration of the upstream driver (``python -m upstream.run``), loaded from YAML.

``RunConfig`` nests the settings of every stage: the synthetic capture source
(``upstream.synthetic.SyntheticCaptureConfig``), the real-capture reader (``RealCaptureConfig``), the
detector (``DetectorConfig``), the parse stage (``upstream.parse.ParseConfig`` with its
``upstream.relations.RelationConfig``), the asset generator (``GeneratorConfig``), the bridge to tasks
(``BridgeConfig``), the placement episodes (``gizmo_gym.env_config.EnvConfig``, the env's own options),
composition (``ComposeConfig``) and scoring (``MetricsConfig``). Every field has a default, so an empty YAML
file is a valid config. The file is read by the project's one loader (``gizmo_gym.config.load_config``): an
unknown key, a wrong type or an out-of-range value raises ``gizmo_gym.errors.ConfigError`` (alias
``upstream.errors.RunConfigError``) naming the file and the field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from gizmo_gym.config import load_config
from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError
from upstream.detectors import GeometricDetector, OracleDetector
from upstream.parse import ParseConfig
from upstream.synthetic import SyntheticCaptureConfig

__all__ = ["RealCaptureConfig", "DetectorConfig", "GeneratorConfig", "BridgeConfig", "ComposeConfig", "MetricsConfig",
           "RunConfig", "default_env_config", "load_run_config"]

KEYFRAME_MODES = ("geometry", "uniform")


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
            raise ConfigError(f"detector.kind: expected 'auto', 'oracle' or 'geometric', got {self.kind!r}")
        for name, cls, reserved in (("oracle", OracleDetector, {"objects", "instance_ids"}),
                                    ("geometric", GeometricDetector, set())):
            allowed = {f.name for f in dataclasses.fields(cls)} - reserved
            bad = set(getattr(self, name)) - allowed
            if bad:
                raise ConfigError(f"detector.{name}: unknown keys {sorted(bad)} (allowed: {sorted(allowed)})")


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
            raise ConfigError(f"generator.kind: expected 'completion' or 'library', got {self.kind!r}")


@dataclass
class BridgeConfig:
    """The task built from each object node (``upstream.bridge.bundle_to_task``).

    Attributes:
        max_frames: views of the node kept in the task, best-seen first (the env shows ``env.num_views`` of
            them, fewer when the node has fewer views).
    """

    max_frames: int = 4

    def __post_init__(self) -> None:
        if self.max_frames < 1:
            raise ConfigError(f"bridge.max_frames: expected an integer >= 1, got {self.max_frames!r}")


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
            raise ConfigError("metrics: scene_samples and object_samples must be >= 16")
        if not (self.scene_fscore_m > 0 and self.fine_fscore_m > 0 and self.object_fscore > 0):
            raise ConfigError("metrics: F-Score thresholds must be > 0")


def default_env_config() -> EnvConfig:
    """The placement env unless the config's ``env:`` section says otherwise (a partial section changes only
    the keys it names): the env's defaults but 64-pixel images and no orthographic views (the driver's policies, expert and noop, do not look at the images)."""
    return EnvConfig(image_size=64, ortho=False)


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
        bridge: the task of each object node.
        env: the placement episodes: ``gizmo_gym.env_config.EnvConfig`` (documented there), starting from
            ``default_env_config()``: a partial ``env:`` section changes only the keys it names. ``tasks`` and ``task_config`` must stay null (each episode's task comes from the
            parse) and so must ``initializer`` (``x0`` is the node's representative box).
        compose: scene composition.
        metrics: scoring.
        seed: seed of the expert policy and the env resets (object ``k`` uses ``seed + k``).
    """

    name: str = "upstream"
    scenes: tuple[int, ...] = (0,)
    synthetic: SyntheticCaptureConfig = field(default_factory=SyntheticCaptureConfig)
    real: RealCaptureConfig = field(default_factory=RealCaptureConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    parse: ParseConfig = field(default_factory=ParseConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    bridge: BridgeConfig = field(default_factory=BridgeConfig)
    env: EnvConfig = field(default_factory=default_env_config)
    compose: ComposeConfig = field(default_factory=ComposeConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        self.scenes = tuple(int(s) for s in self.scenes)
        if not self.scenes or min(self.scenes) < 0:
            raise ConfigError("scenes: expected a non-empty list of scene indices >= 0")
        if self.parse.keyframes not in KEYFRAME_MODES:
            raise ConfigError(f"parse.keyframes: expected 'geometry' or 'uniform', got {self.parse.keyframes!r}")
        self.env.validate()
        for name, why in (("tasks", "each episode's task comes from the parse"),
                          ("task_config", "each episode's task comes from the parse"),
                          ("initializer", "x0 is the node's representative box")):
            if getattr(self.env, name) is not None:
                raise ConfigError(f"env.{name}: must be null in an upstream config ({why}), got {getattr(self.env, name)!r}")


def load_run_config(path: str | Path | None = None) -> RunConfig:
    """``RunConfig`` from a YAML file (``gizmo_gym.config.load_config``); ``None``: the defaults.

    Raises:
        ConfigError: a missing file, invalid YAML, or a key or value that does not fit (file and field named).
    """
    return RunConfig() if path is None else load_config(path, RunConfig)
