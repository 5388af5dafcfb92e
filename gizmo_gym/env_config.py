"""The env's options, documented once, and the one way to build the env from them.

Every caller (``python -m expert``, ``expert.generate``, evaluation, GRPO rollouts, SFT warm-up, ``upstream``)
builds ``GizmoPlacement-v0`` through :func:`make_env`, which goes through ``gymnasium.make`` (so every env
gets Gymnasium's ``OrderEnforcing`` and ``PassiveEnvChecker``). A run config that needs an env nests one
:class:`EnvConfig` under its ``env:`` key instead of re-declaring the options.

Example:
    >>> cfg = EnvConfig(image_size=64, ortho=False)
    >>> cfg.kwargs()["image_size"], cfg.kwargs()["ortho"]
    (64, False)
    >>> EnvConfig(num_views=5).validate()
    Traceback (most recent call last):
    ...
    gizmo_gym.errors.ConfigError: env.num_views: expected an integer from 1 to 4, got 5
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from gizmo_gym.config import check_int, check_real, is_int
from gizmo_gym.errors import ConfigError

__all__ = ["CLOUDS", "ENV_ID", "EnvConfig", "INVALID_POLICIES", "make_env"]

ENV_ID = "GizmoPlacement-v0"
INVALID_POLICIES = ("terminate", "reject")
CLOUDS = ("scene", "target")
"""Point clouds the overlays can show: the fused scene, or only the target's own observed points."""
NON_LAYOUT_FIELDS = ("tasks", "task_config", "initializer", "exclude_symmetric", "asset_points")
"""The options that pick tasks or score them, not what an observation looks like (see ``EnvConfig.layout``)."""
MAX_VIEWS = 4
"""Main views: the paper shows at most four capture frames."""
MAX_AUX_VIEWS = 8
"""Auxiliary views (more frames of the same capture); more would only repeat the evidence."""
IMAGE_SIZE_RANGE = (32, 2048)
"""Image side in pixels: below 32 the overlay is unreadable; above 2048 one observation exceeds ~100 MB."""
ASSET_POINTS_RANGE = (16, 1_000_000)
"""Surface samples of the asset for ADD-SB: too few make the metric noise; the upper bound keeps it in memory."""


def _int(name: str, value, lo: int, hi: int | None = None) -> int:
    return check_int(f"env.{name}", value, lo, hi)


@dataclass(frozen=True)
class EnvConfig:
    """The options of ``GizmoPlacement-v0`` (the keyword arguments of ``gymnasium.make``).

    YAML: the ``env:`` mapping of a data, SFT warm-up, GRPO, evaluation or upstream config.
    """

    tasks: str | None = None
    """A directory of task files (or one task file) to draw from in order; ``None``: generate tasks."""
    task_config: str | None = None
    """YAML of a ``gizmo_gym.tasks.TaskGenConfig`` for generated tasks (``None``: the embedded default)."""
    initializer: str | None = None
    """Initial-pose distribution: ``random``, ``boxer``, ``any6d``, ``sam3d`` (paper Table 3). A task whose
    ``x0`` already comes from it keeps that ``x0`` (generated tasks draw theirs from the task seed, with this
    initializer); any other task gets ``x0`` re-drawn at reset. ``None`` keeps each task's stored ``x0``."""
    max_turns: int = 12
    """Turn budget per episode (the paper's 12); the episode is truncated after it."""
    num_views: int = 1
    """Main views (1-4): the captured RGB paired with an overlay render from the same camera."""
    aux_views: int = 0
    """Auxiliary overlay views from further capture frames (0-8)."""
    ortho: bool = True
    """Add the orthographic overlays of ``ortho_axes``."""
    ortho_axes: tuple[str, ...] = ("x", "y", "z")
    """The orthographic overlay views shown when ``ortho`` is true, in order: local axes, signed or not
    (``"x"`` is ``"+x"``: the view from the box's +x side; ``"-z"`` the view from below). Non-empty, no axis
    twice (``"z"`` and ``"+z"`` are the same). YAML: a list; stored as a tuple."""
    overlay_asset: bool = True
    """Draw the asset in the overlay renders (main, aux and orthographic). False: they show the cloud, the
    yellow box and the gizmo only, so no asset surface and no occlusion cue. The ``permute_axis`` asset
    views keep the asset."""
    overlay_gizmo: bool = True
    """Draw the gizmo (arrows and letters) in the overlay renders; the box wireframe stays either way. The
    ``permute_axis`` asset views keep it."""
    captions: bool = True
    """Draw each image's caption into its top-left corner. The captions are in ``info["captions"]`` and in
    the prompt either way."""
    cloud: str = "scene"
    """The point cloud of the overlays: ``scene`` (the fused scene cloud) or ``target`` (only the target's
    observed points: the valid depth inside the mask of every capture frame that has one, back-projected,
    with that frame's colours; a task without any mask raises ``TaskError``)."""
    cloud_color: tuple[int, int, int] | None = None
    """Paint every overlay cloud point this RGB colour (three integers 0-255) instead of its captured colour;
    ``None`` keeps the captured colours. With one colour the cloud's shape is its only cue (the skill
    diagnostic draws the target's points white). YAML: a list; stored as a tuple."""
    point_radius: float | None = None
    """Splat radius of the overlay cloud's points in metres (``None``: 0.6 x the cloud's median point spacing, so
    neighbouring splats just touch). A larger radius draws a sparse or thin cloud as a solid shape."""
    system_prompt: str | None = None
    """System prompt of every chat conversation built from this env's observations (``None``:
    ``gizmo_gym.conversation.SYSTEM_PROMPT``). Expert data, SFT, GRPO rollouts and evaluation all take it from
    here, so a policy is trained and scored on the same text."""
    image_history: int | None = None
    """Images of only the ``N`` newest observations in a conversation; older user turns keep their text with
    the marker "(images of this turn omitted)". ``None``: every image of the history (the paper's ``h_t``)."""
    image_size: int = 448
    """Side of every image in pixels (32-2048)."""
    invalid_action: str = "terminate"
    """``terminate`` (the episode ends) or ``reject`` (state unchanged, the reason is shown, the episode goes
    on). Either way an episode that emitted an invalid action scores 0 (the paper's rule)."""
    exclude_symmetric: bool = False
    """Skip tasks with a symmetry annotation (the paper's RL setting)."""
    asset_points: int = 2048
    """Surface samples of the asset used for ADD-SB (16 to 1e6)."""

    def __post_init__(self):
        # a YAML / Python list of axes is kept as a tuple: the config stays hashable and compares by value
        for name in ("ortho_axes", "cloud_color"):
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))

    def validate(self) -> "EnvConfig":
        """Check every field; return ``self``.

        Raises:
            ConfigError: naming the field (``env.<name>``) and what is allowed.
        """
        from gizmo_gym.tasks.initializers import ALL_INITIALIZERS

        for name in ("tasks", "task_config"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, str) and v):
                raise ConfigError(f"env.{name}: expected a path or null, got {v!r}")
        if self.initializer is not None and self.initializer not in ALL_INITIALIZERS:
            raise ConfigError(f"env.initializer: expected one of {list(ALL_INITIALIZERS)} or null, got {self.initializer!r}")
        _int("max_turns", self.max_turns, 1)
        _int("num_views", self.num_views, 1, MAX_VIEWS)
        _int("aux_views", self.aux_views, 0, MAX_AUX_VIEWS)
        _int("image_size", self.image_size, *IMAGE_SIZE_RANGE)
        _int("asset_points", self.asset_points, *ASSET_POINTS_RANGE)
        for name in ("ortho", "exclude_symmetric", "overlay_asset", "overlay_gizmo", "captions"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigError(f"env.{name}: expected true or false, got {getattr(self, name)!r}")
        if self.invalid_action not in INVALID_POLICIES:
            raise ConfigError(f"env.invalid_action: expected one of {list(INVALID_POLICIES)}, got {self.invalid_action!r}")
        self.signed_ortho_axes()
        if self.cloud not in CLOUDS:
            raise ConfigError(f"env.cloud: expected one of {list(CLOUDS)}, got {self.cloud!r}")
        c = self.cloud_color
        if c is not None and not (isinstance(c, tuple) and len(c) == 3 and all(is_int(x) and 0 <= x <= 255 for x in c)):
            raise ConfigError(f"env.cloud_color: expected null or three integers from 0 to 255 (RGB), got {c!r}")
        if self.point_radius is not None:
            check_real("env.point_radius", self.point_radius, 0.0, 1.0, lo_open=True)
        if self.system_prompt is not None and not (isinstance(self.system_prompt, str) and self.system_prompt.strip()):
            raise ConfigError(f"env.system_prompt: expected a non-empty string or null, got {self.system_prompt!r}")
        if self.image_history is not None:
            check_int("env.image_history", self.image_history, 1, allowed="an integer >= 1 or null")
        return self

    def signed_ortho_axes(self) -> tuple[str, ...]:
        """``ortho_axes`` in signed form (``("+x", "-z")``), checked.

        Raises:
            ConfigError: not a non-empty list of distinct axes from x, y, z, +x, -x, +y, -y, +z, -z.
        """
        from gizmo_gym.errors import RenderError
        from gizmo_gym.render.canonical import signed_axis

        axes = self.ortho_axes
        want = "a non-empty list of distinct axes from x, y, z, +x, -x, +y, -y, +z, -z"
        if not isinstance(axes, (list, tuple)) or not axes:
            raise ConfigError(f"env.ortho_axes: expected {want}, got {axes!r}")
        try:
            signed = tuple(signed_axis(a) for a in axes)
        except RenderError:
            raise ConfigError(f"env.ortho_axes: expected {want}, got {axes!r}") from None
        for i, a in enumerate(signed):
            if a in signed[:i]:
                raise ConfigError(f"env.ortho_axes: {axes[signed.index(a)]!r} and {axes[i]!r} are the same view {a}; "
                                  f"expected {want}, got {axes!r}")
        return signed

    def replace(self, **changes) -> "EnvConfig":
        """A copy with ``changes`` applied (unknown names raise ``ConfigError``)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ConfigError(f"env: unknown option(s) {unknown}; known: {sorted(f.name for f in dataclasses.fields(self))}")
        return dataclasses.replace(self, **changes)

    def layout(self) -> dict[str, Any]:
        """The options that decide what a policy sees and how its conversation reads (views, image size, overlay
        and cloud options, system prompt, image history, turn budget, invalid-action policy), as plain data. Two
        configs with equal layouts show a policy the same kind of observation whatever their tasks are; data,
        SFT, GRPO and evaluation of one policy must agree on it."""
        out = {k: v for k, v in dataclasses.asdict(self).items() if k not in NON_LAYOUT_FIELDS}
        out["ortho_axes"] = list(self.signed_ortho_axes()) if self.ortho else []
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``gymnasium.make(ENV_ID, ...)``."""
        return dataclasses.asdict(self)


def make_env(config: EnvConfig | None = None, *, tasks: Any = None, render_mode: str | None = None, **overrides):
    """Build ``GizmoPlacement-v0`` through ``gymnasium.make``.

    Args:
        config: the options (``None``: the defaults, i.e. ``gymnasium.make("GizmoPlacement-v0")``).
        tasks: in-memory tasks (a ``Task`` or a sequence) instead of ``config.tasks``; for callers that build
            tasks themselves (e.g. ``upstream``).
        render_mode: ``None`` or ``"rgb_array"``.
        **overrides: ``EnvConfig`` fields to replace.

    Returns:
        The wrapped env; ``env.unwrapped`` is the ``GizmoPlacementEnv``.

    Raises:
        ConfigError: an unknown option or a value outside its documented range.
    """
    import gymnasium as gym

    import gizmo_gym  # noqa: F401  (registers ENV_ID)

    cfg = (config or EnvConfig()).replace(**overrides).validate()
    kwargs = cfg.kwargs()
    if tasks is not None:
        kwargs["tasks"] = tasks
    return gym.make(ENV_ID, render_mode=render_mode, **kwargs)

