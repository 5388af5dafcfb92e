"""``GizmoPlacement-v0``: the paper's multi-turn placement loop (Eq. 4) as a Gymnasium environment.

Imports the pose math, the grammar, the metrics, the reward, the renderer and the tasks; nothing from
``expert``, ``trainers`` or ``upstream``.
"""

from __future__ import annotations

import dataclasses
import os
import string
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gizmo_gym.actions import MAX_ACTION_CHARS, Action, ActionError, Stop, SwitchObs, apply_action, format_action, parse_action
from gizmo_gym.conversation import instruction_text
from gizmo_gym.env_config import EnvConfig
from gizmo_gym.errors import ConfigError, PoseError, TaskError
from gizmo_gym.pose import PoseState
from gizmo_gym.rewards import giou_level, quantized_reward, rotation_level
from gizmo_gym.scoring import TaskScorer

__all__ = ["GizmoPlacementEnv", "TEXT_CHARSET", "MAX_PROMPT_CHARS", "RESET_OPTIONS"]

#: Characters of the action and prompt spaces: printable ASCII (Gymnasium's default charset lacks
#: ``<``, ``{`` and ``"``). Any Python string is accepted by ``step``; this only describes the space.
TEXT_CHARSET = "".join(sorted(set(string.printable)))
MAX_PROMPT_CHARS = 4096
#: The keys ``reset(options=...)`` accepts.
RESET_OPTIONS = ("task",)


@dataclass
class _Episode:
    state: PoseState
    turn: int = 0
    mode: str = "default"
    last_error: str | None = None
    done: bool = False
    invalid: bool = False


class GizmoPlacementEnv(gym.Env):
    """Align a 3D asset to an RGB-D capture by operating a gizmo, one XML action per turn.

    **Task Description.** The asset (a mesh in a unit-box canonical frame) starts at ``x0 = (p, R, s)``
    and must reach the hidden target ``x*``. Each turn the policy sees the capture and renders of the
    scene point cloud with the asset, its yellow 3D box and the RGB gizmo, and replies with one action
    text: ``update_pose`` (Eq. 5), ``permute_axis`` (Eq. 6), ``switch_obs`` (next observation shows six
    signed-axis asset views) or ``stop``.

    **Randomizations.** Tasks come from ``tasks`` (a directory of task files, a task, or a list) or are
    generated per reset from ``task_config`` (the embedded default when both are None); the initial pose
    follows ``initializer`` (``random``, ``boxer``, ``any6d``, ``sam3d``). ``reset(seed=...)`` fixes both.

    **Success Conditions.** The final step's reward is the quantized reward of Eq. 7: joint success
    needs GIoU >= 0.85 and rotation error <= 10°; the maximum, 9/8, needs GIoU >= 0.925, rotation error
    <= 5° and a ``stop``. An episode that emitted an invalid action scores 0 under both ``invalid_action``
    policies; the policy only decides whether the episode goes on.

    Args:
        tasks: a task directory / task file path, a ``Task``, or a sequence of tasks. None = generate.
        task_config: a ``TaskGenConfig`` or the path of its YAML (used when ``tasks`` is None).
        initializer: initial-pose distribution of ``x0``: a task whose ``x0`` already comes from it keeps
            it (stored and generated tasks reproduce exactly), any other gets one re-drawn from
            ``np_random`` at reset; None keeps each task's stored ``x0``.
        max_turns: turn budget (the paper's 12); the episode is truncated after it.
        num_views: main views (1-4): capture RGB paired with an overlay render from the same camera.
        aux_views: auxiliary overlay views from further capture frames.
        ortho: add the orthographic overlays of ``ortho_axes``.
        ortho_axes: the orthographic views, signed or unsigned local axes (``("x", "y", "z")``, ``["-z"]``).
        overlay_asset: draw the asset in the overlay renders (False: cloud, box and gizmo only, no occlusion
            cue); the ``permute_axis`` asset views keep it.
        overlay_gizmo: draw the gizmo arrows and letters in the overlay renders (the box stays).
        captions: draw each image's caption into it (``info["captions"]`` and the prompt have them anyway).
        cloud: ``"scene"`` (the fused scene cloud) or ``"target"`` (the target's observed points only: valid
            depth inside each frame's mask, back-projected, with the frame's colours).
        image_size: every image is ``image_size x image_size`` RGB.
        invalid_action: ``"terminate"`` (the episode ends) or ``"reject"`` (state unchanged, the reason
            appears in the next prompt, the turn counts, the episode goes on). Either way the episode's
            final reward is 0.
        exclude_symmetric: skip tasks with a symmetry annotation (the paper's RL setting).
        asset_points: surface samples of the asset used for ADD-SB.
        render_mode: None or ``"rgb_array"`` (one labelled composite of the current images).

    The options and their ranges are those of ``gizmo_gym.env_config.EnvConfig`` (``make_env`` builds the
    env from one); the read-only ``task_source``, ``task_config`` and ``num_tasks`` say where tasks come from.

    Raises:
        ConfigError: an option outside its range (checked by ``EnvConfig.validate``).
        TaskError: an empty task source, or a task file that does not load; with ``cloud="target"``, a task
            none of whose frames has a mask (raised when its renderer is built, i.e. by ``reset``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        tasks: Any = None,
        task_config: Any = None,
        initializer: str | None = None,
        max_turns: int = 12,
        num_views: int = 1,
        aux_views: int = 0,
        ortho: bool = True,
        ortho_axes: Sequence[str] = ("x", "y", "z"),
        overlay_asset: bool = True,
        overlay_gizmo: bool = True,
        captions: bool = True,
        cloud: str = "scene",
        cloud_color: Sequence[int] | None = None,
        point_radius: float | None = None,
        system_prompt: str | None = None,
        image_history: int | None = None,
        image_size: int = 448,
        invalid_action: str = "terminate",
        exclude_symmetric: bool = False,
        asset_points: int = 2048,
        render_mode: str | None = None,
    ):
        from gizmo_gym import tasks as T  # imported here: task generation pulls in trimesh and the meshes

        # one validation layer: the options of EnvConfig (in-memory task sources are checked below)
        config = EnvConfig(
            initializer=initializer, max_turns=_plain(max_turns), num_views=_plain(num_views),
            aux_views=_plain(aux_views), ortho=_plain(ortho), ortho_axes=ortho_axes,
            overlay_asset=_plain(overlay_asset), overlay_gizmo=_plain(overlay_gizmo), captions=_plain(captions),
            cloud=cloud, cloud_color=None if cloud_color is None else tuple(_plain(c) for c in cloud_color),
            point_radius=_plain(point_radius), system_prompt=system_prompt, image_history=_plain(image_history),
            image_size=_plain(image_size), invalid_action=invalid_action,
            exclude_symmetric=_plain(exclude_symmetric), asset_points=_plain(asset_points),
        ).validate()
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.max_turns = int(max_turns)
        self.num_views = int(num_views)
        self.aux_views = int(aux_views)
        #: The orthographic views shown, in signed form (``("+x", "+y", "+z")``); empty when ``ortho`` is off.
        self.ortho_axes = config.signed_ortho_axes() if ortho else ()
        self.overlay_asset = bool(overlay_asset)
        self.overlay_gizmo = bool(overlay_gizmo)
        self.captions = bool(captions)
        self.cloud = cloud
        self.cloud_color = config.cloud_color
        self.point_radius = config.point_radius
        #: The conversation options (see :meth:`conversation`).
        self.system_prompt = system_prompt
        self.image_history = config.image_history
        self.image_size = int(image_size)
        self.invalid_action = invalid_action
        self.exclude_symmetric = bool(exclude_symmetric)
        self.initializer = initializer
        self.asset_points = int(asset_points)
        self.render_mode = render_mode

        self._task_source: Sequence | None = None
        self._task_config = None
        if tasks is None:
            cfg = task_config
            if cfg is None:
                cfg = T.default_config()
            elif isinstance(cfg, (str, os.PathLike)):
                cfg = T.TaskGenConfig.from_yaml(cfg)
            if initializer is not None:
                cfg = dataclasses.replace(cfg, initializer=initializer)
            self._task_config = cfg
        elif isinstance(tasks, T.Task):
            self._task_source = (tasks,)
        elif isinstance(tasks, (str, os.PathLike)):
            p = Path(tasks)
            self._task_source = T.TaskSet(p) if p.is_dir() else (T.load_task(p),)
        else:
            self._task_source = tasks if isinstance(tasks, T.TaskSet) else tuple(tasks)
        if self._task_source is not None and len(self._task_source) == 0:
            raise TaskError("the task source is empty")

        n_default = 2 * self.num_views + self.aux_views + len(self.ortho_axes)
        n_switch = 2 * self.num_views + 6
        self.max_images = max(n_default, n_switch)
        S = self.image_size
        self.observation_space = spaces.Dict(
            {
                "images": spaces.Box(0, 255, (self.max_images, S, S, 3), np.uint8),
                "image_valid": spaces.MultiBinary(self.max_images),
                "prompt": spaces.Text(max_length=MAX_PROMPT_CHARS, min_length=1, charset=TEXT_CHARSET),
            }
        )
        self.action_space = spaces.Text(max_length=MAX_ACTION_CHARS, min_length=0, charset=TEXT_CHARSET)

        self.task = None
        self._gen_index, self._gen_block = 0, 0
        self._renderer = None
        self._renderer_task_id: str | None = None  # the task the renderer draws (its own or a shared one)
        self._owns_renderer = True  # False: another env's (share_renderer), never released here
        self._box2d: list[int] | None = None  # the target's 2D box in the first input image as shown
        self._scorer: TaskScorer | None = None
        self._ep: _Episode | None = None
        self._last_obs: dict | None = None
        self._last_captions: list[str] = []
        #: Seconds spent in the renderer since construction (for throughput breakdowns).
        self.render_seconds = 0.0

    # ------------------------------------------------------------------ task source (read-only)
    @property
    def task_source(self) -> Sequence | None:
        """The tasks drawn from (a ``TaskSet`` or a tuple of ``Task``), or ``None`` when tasks are generated.

        ``reset(options={"task": i})`` picks ``task_source[i]``; an unseeded draw picks a random one."""
        return self._task_source

    @property
    def task_config(self):
        """The ``TaskGenConfig`` that generated tasks come from (with ``initializer`` applied), or ``None``
        when tasks come from ``task_source``. ``reset(options={"task": seed})`` generates
        ``gizmo_gym.tasks.generate_task(task_config, seed)``."""
        return self._task_config

    @property
    def num_tasks(self) -> int | None:
        """``len(task_source)``, or ``None`` when tasks are generated (the generator has no end)."""
        return None if self._task_source is None else len(self._task_source)

    # ------------------------------------------------------------------ conversations
    def conversation(self, observations, actions, *, train=None, as_pil: bool = True) -> dict:
        """The chat conversation (``messages`` + ``images``) of an episode's observations and actions, built by
        ``gizmo_gym.conversation.build_conversation`` with this env's ``system_prompt`` and ``image_history``:
        the one place expert data, SFT warm-up sets, GRPO rollouts and evaluation take their text from.

        Args:
            observations: this env's observations, one per turn.
            actions: the action texts taken after each (one fewer while awaiting the next action).
            train: per-assistant-turn loss flags (default all True).
            as_pil: images as ``PIL.Image`` (TRL's format) or numpy arrays.
        """
        from gizmo_gym.conversation import SYSTEM_PROMPT, build_conversation

        return build_conversation(observations, actions, train=train, as_pil=as_pil,
                                  system_prompt=SYSTEM_PROMPT if self.system_prompt is None else self.system_prompt,
                                  max_image_turns=self.image_history)

    # ------------------------------------------------------------------ task handling
    def _task_option(self, options) -> Any:
        """The checked ``options["task"]`` of ``reset``: a ``Task``, an index of ``task_source``, a generator
        seed, or None (draw one). Raises ``ConfigError`` naming the option and what is allowed."""
        from gizmo_gym import tasks as T

        if options is None:
            return None
        if not isinstance(options, dict):
            raise ConfigError(f"reset options: expected a dict such as {{'task': 0}} or None, got {type(options).__name__}")
        unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
        if unknown:
            raise ConfigError(f"reset options: unknown key(s) {unknown}; known: {list(RESET_OPTIONS)}")
        opt = options.get("task")
        if opt is None or isinstance(opt, T.Task):
            return opt
        is_int = isinstance(opt, (int, np.integer)) and not isinstance(opt, (bool, np.bool_))
        if self._task_source is None:
            if not (is_int and opt >= 0):
                raise ConfigError(f"reset options.task: expected a Task or a generator seed (an integer >= 0), got {opt!r}")
            return int(opt)
        n = len(self._task_source)
        if is_int and 0 <= opt < n:
            return int(opt)
        if isinstance(opt, str):
            ids = self._task_source.ids if isinstance(self._task_source, T.TaskSet) else [t.task_id for t in self._task_source]
            if opt in ids:
                return ids.index(opt)
        raise ConfigError(f"reset options.task: expected a Task, an index from 0 to {n - 1} or a task id of task_source, got {opt!r}")

    def _draw_task(self, opt):
        """The task of ``opt`` (a checked ``options["task"]``, see ``_task_option``) with its ``x0``."""
        from gizmo_gym import tasks as T

        if isinstance(opt, T.Task):
            task = opt
        elif opt is not None and self._task_source is not None:
            task = self._task_source[opt]
        elif opt is not None:
            task = T.generate_task(self._task_config, opt)
        elif self._task_source is not None:
            for _ in range(1000):
                task = self._task_source[int(self.np_random.integers(len(self._task_source)))]
                if not (self.exclude_symmetric and task.symmetry):
                    break
            else:
                raise TaskError("exclude_symmetric=True but every task drawn had a symmetry annotation")
        else:
            for _ in range(1000):
                task = T.generate_task(self._task_config, self._next_generated_seed())
                if not (self.exclude_symmetric and task.symmetry):
                    break
            else:
                raise TaskError("exclude_symmetric=True but every generated task was symmetric")
        # a task whose x0 already comes from the requested distribution keeps it (stored and generated tasks
        # reproduce exactly); any other task gets its x0 re-drawn from np_random
        if self.initializer is not None and task.initializer != self.initializer:
            rng = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
            x0 = T.initial_pose_for_task(task, self.initializer, rng)
            task = task.with_initial(x0, self.initializer)
        return task

    def _next_generated_seed(self) -> int:
        """Task seed for the next generated task. Consecutive resets walk through the targets of one scene
        (``targets_per_scene`` tasks share a scene, which the generator caches), so a reset usually costs
        a few milliseconds instead of a new scene; the scene block is drawn from ``np_random``."""
        tps = int(getattr(self._task_config, "targets_per_scene", 1))
        if self._gen_index % tps == 0:
            self._gen_block = int(self.np_random.integers((2**31 - 1) // tps))
        seed = self._gen_block * tps + self._gen_index % tps
        self._gen_index += 1
        return seed

    def _set_task(self, task) -> None:
        same_task = self._renderer is not None and self._renderer_task_id == task.task_id
        same_target = same_task and self._scorer is not None and self._scorer.task.target is task.target
        self.task = task
        if not same_task and self._renderer is not None:
            if self._owns_renderer:
                self._renderer.release()
            self._renderer = None  # built by _observe
        if not same_target:
            self._scorer = TaskScorer(task, self.asset_points)
        f0 = task.frames[0] if task.frames else None
        self._box2d = None if f0 is None or f0.box2d is None else _box_in_input_image(f0, self.image_size)

    def _ensure_renderer(self):
        """The renderer of the current task, built on first use (after ``reset``, ``close`` or unpickling).

        Raises:
            TaskError: ``cloud="target"`` and no frame of the task has a mask.
        """
        if self._renderer is None:
            from gizmo_gym.render import ObservationRenderer

            task = self.task
            points, colors = (task.scene_points, task.scene_colors) if self.cloud == "scene" else _target_cloud(task)
            if self.cloud_color is not None:
                colors = np.broadcast_to(np.asarray(self.cloud_color, np.uint8), np.shape(points))
            frames = [(f.rgb, f.K, f.cam_to_world) for f in task.frames[: self.num_views + self.aux_views]]
            self._renderer = ObservationRenderer(
                points, colors, task.asset_vertices, task.asset_faces, task.asset_colors,
                frames, image_size=self.image_size, draw_asset=self.overlay_asset, draw_gizmo=self.overlay_gizmo,
                draw_captions=self.captions, point_radius=self.point_radius,
            )
            self._renderer_task_id, self._owns_renderer = task.task_id, True
        return self._renderer

    def share_renderer(self, other: "GizmoPlacementEnv") -> None:
        """Draw with ``other``'s renderer (built if needed) while this env is on ``other``'s task.

        Call it before ``reset(options={"task": other.task})``: that reset then keeps the renderer, as a reset on
        the same task does, instead of building one (cloud sort, uploads, cached layers and G-buffers). A
        renderer's images depend only on the pose and mode, so the observations do not change. The K envs of a
        GRPO group hold one renderer this way (``trainers.rollouts``). Only ``other`` releases it (``close`` or
        its next task); this env drops it on its next task. Both envs must render from one thread.

        Raises:
            ConfigError: the two envs draw with different render options.
        """
        keys = ("image_size", "num_views", "aux_views", "overlay_asset", "overlay_gizmo", "captions", "cloud",
                "cloud_color", "point_radius")
        if any(getattr(self, k) != getattr(other, k) for k in keys):
            raise ConfigError("share_renderer: the envs draw with different render options ("
                              + ", ".join(k for k in keys if getattr(self, k) != getattr(other, k)) + ")")
        renderer = other._ensure_renderer()
        if self._renderer is not None and self._renderer is not renderer and self._owns_renderer:
            self._renderer.release()
        self._renderer, self._renderer_task_id, self._owns_renderer = renderer, other.task.task_id, other is self

    def __getstate__(self) -> dict:
        """Pickling and ``copy.deepcopy`` drop the renderer (GL state cannot be copied); the copy builds its
        own on its next observation and continues the episode identically."""
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    # ------------------------------------------------------------------ metrics
    def evaluate(self, state: PoseState | None = None) -> dict:
        """Every continuous metric of ``state`` (default: the current one) against the hidden target
        (``gizmo_gym.scoring.TaskScorer``)."""
        return self._scorer.evaluate(self._ep.state if state is None else state)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode: draw a task, set the pose to its ``x0`` and render the first observation.

        Args:
            seed: seeds ``np_random``: the task draw and, for a task whose ``x0`` comes from another
                distribution than ``initializer``, the re-drawn ``x0``; the same seed gives the same episode.
                A seeded reset also restarts the walk through generated scenes.
            options: None or a dict with the one key ``"task"`` (``RESET_OPTIONS``), which picks the task:
                a ``Task``; with ``task_source``, an index from 0 to ``num_tasks - 1`` or a task id; when
                tasks are generated, a generator seed (an integer >= 0: the task
                ``generate_task(task_config, seed)``). Without it a task is drawn from ``np_random``.

        Returns:
            ``(observation, info)``: the observation dict (``images``, ``image_valid``, ``prompt``) and the
            info dict of ``step`` with ``turn == 0`` and ``action.name`` None.

        Raises:
            ConfigError: ``options`` is not such a dict (an unknown key, or a ``task`` value that is none
                of the above: a float, a bool, a negative or out-of-range index, an unknown id).
            TaskError: ``exclude_symmetric`` is set and 1000 draws in a row were symmetric.
        """
        option = self._task_option(options)  # checked first: a bad option changes nothing
        super().reset(seed=seed)
        if seed is not None:
            self._gen_index = 0  # a seeded reset starts a fresh scene block: same seed, same tasks
        self._set_task(self._draw_task(option))
        self._ep = _Episode(state=self.task.initial)
        obs = self._observe()
        return obs, self._info(None, True, None)

    def step(self, action: str) -> tuple[dict, float, bool, bool, dict]:
        """Apply one action text and render the next observation.

        Any string is accepted: text the grammar rejects (or an update the pose bounds refuse) is an invalid
        action, reported in ``info["action"]``; it ends the episode under ``invalid_action="terminate"``
        and leaves the state unchanged under ``"reject"``. Either way the episode's final reward is 0.

        Args:
            action: one XML action (``update_pose``, ``permute_axis``, ``switch_obs`` or ``stop``).

        Returns:
            ``(observation, reward, terminated, truncated, info)``. ``reward`` is 0 until the episode ends,
            then the quantized reward of Eq. 7 (``gizmo_gym.rewards.quantized_reward``). ``terminated``: a
            ``stop`` or, under ``terminate``, an invalid action; ``truncated``: the turn budget is spent.
            ``info`` holds ``pose``, ``metrics``, ``levels``, ``action``, ``turn``, ``turns_left``, ``mode``,
            ``task_id``, ``initializer`` and ``captions`` (docs/env.md), with the same keys and value types
            at every step, so vector envs can batch the infos of envs that took different actions.

        Raises:
            RuntimeError: ``reset`` was not called, or the episode has already ended.
        """
        if self._ep is None:
            raise RuntimeError("call reset() before step()")
        if self._ep.done:
            raise RuntimeError("the episode has ended; call reset()")
        ep = self._ep
        ep.turn += 1
        parsed: Action | None = None
        reason = None
        next_mode = "default"
        try:
            parsed = parse_action(action)
            ep.state = apply_action(ep.state, parsed)
            if isinstance(parsed, SwitchObs):
                next_mode = parsed.mode
        except (ActionError, PoseError) as e:
            reason = _ascii(str(e))
        valid = reason is None
        stopped = valid and isinstance(parsed, Stop)
        terminated = stopped or (not valid and self.invalid_action == "terminate")
        truncated = not terminated and ep.turn >= self.max_turns
        if not valid:
            ep.invalid = True
        ep.last_error = reason
        ep.mode = next_mode if valid else ep.mode if self.invalid_action == "reject" else "default"
        ep.done = terminated or truncated
        obs = self._observe()
        info = self._info(parsed, valid, reason)
        reward = 0.0
        if ep.done:
            m = info["metrics"]  # an episode that emitted an invalid action scores 0 under either policy
            reward = quantized_reward(m["giou_3d"], m["rotation_error_deg"], stopped=stopped, valid=not ep.invalid)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def _info(self, parsed, valid: bool, reason: str | None) -> dict:
        m = {k: float(v) for k, v in self.evaluate().items()}
        return {
            "pose": self._ep.state.to_dict(),
            "metrics": m,
            "levels": {"giou": int(giou_level(m["giou_3d"])), "rotation": int(rotation_level(m["rotation_error_deg"]))},
            "action": {"name": None if parsed is None else parsed.name, "valid": bool(valid), "reason": reason,
                       "parsed": format_action(parsed) if parsed is not None and valid else None},
            "turn": int(self._ep.turn),
            "turns_left": int(self.max_turns - self._ep.turn),
            "mode": self._ep.mode,
            "task_id": self.task.task_id,
            "initializer": self.task.initializer,
            "captions": list(self._last_captions),
        }

    def _observe(self) -> dict:
        ep, task = self._ep, self.task
        n_frames = min(len(task.frames), self.num_views + self.aux_views)
        main = list(range(min(self.num_views, n_frames)))
        aux = list(range(len(main), n_frames))
        t0 = time.perf_counter()
        views = self._ensure_renderer().render_views(
            ep.state, mode=ep.mode, main_frames=main, aux_frames=aux if ep.mode == "default" else [],
            ortho_axes=self.ortho_axes,
        )
        self.render_seconds += time.perf_counter() - t0
        S = self.image_size
        images = np.zeros((self.max_images, S, S, 3), np.uint8)
        valid = np.zeros(self.max_images, np.int8)
        for i, (_, img) in enumerate(views[: self.max_images]):
            images[i] = img
            valid[i] = 1
        self._last_captions = [c for c, _ in views[: self.max_images]]
        prompt = instruction_text(
            category=task.category, referring_text=task.referring_text,
            box2d=self._box2d, turn=ep.turn, max_turns=self.max_turns,
            captions=self._last_captions, last_error=ep.last_error, mode=ep.mode,
        )
        obs = {"images": images, "image_valid": valid, "prompt": _ascii(prompt)[:MAX_PROMPT_CHARS]}
        self._last_obs = obs
        return obs

    def render(self):
        """The current observation's images as one composite (rows of four, as the observation shows them).

        Returns:
            A ``(rows * image_size, min(4, n) * image_size, 3)`` uint8 array of the ``n`` images of the last
            observation, the empty cells of the last row gray (32); ``None`` unless ``render_mode`` is
            ``"rgb_array"`` and ``reset`` has been called.
        """
        if self.render_mode != "rgb_array" or self._last_obs is None:
            return None
        from gizmo_gym.render.tiling import tile_images

        imgs = self._last_obs["images"][: len(self._last_captions)]  # captions drawn in by the renderer, unless off
        return tile_images(imgs, per_row=4, fill=32)

    def close(self) -> None:
        """Release the renderer's GL resources (the process's EGL context stays for other envs). The env
        can be reset again afterwards; closing twice is harmless."""
        if self._renderer is not None:
            if self._owns_renderer:
                self._renderer.release()
            self._renderer = None
        super().close()

    # convenience for privileged code (the expert) and tests
    @property
    def state(self) -> PoseState:
        """The current pose (read-only; change it only through ``step``)."""
        return self._ep.state


def _target_cloud(task) -> tuple[np.ndarray, np.ndarray]:
    """The target's observed points and their colours: in every frame of ``task`` that has a mask, the valid
    depth inside it back-projected (``gizmo_gym.tasks.capture.backproject``), coloured by that frame's rgb.

    Only the capture and its segmentation are used, never the target pose or ``object_points``.

    Raises:
        TaskError: no frame of ``task`` has a mask.
    """
    from gizmo_gym.tasks.capture import backproject

    points, colors = [], []
    for f in task.frames:
        if f.mask is not None:
            p, idx = backproject(f.depth, f.K, f.cam_to_world, f.mask)
            points.append(p.astype(np.float32))
            colors.append(f.rgb.reshape(-1, 3)[idx])
    if not points:
        raise TaskError(f"task {task.task_id!r}: env.cloud='target' needs the target's mask in at least one frame; "
                        "this task has none (use env.cloud='scene')")
    return np.concatenate(points), np.concatenate(colors)


def _box_in_input_image(frame, size: int) -> list[int]:
    """``frame.box2d`` (capture pixels, x2 and y2 exclusive) in the ``size x size`` input image the policy
    sees: the capture resized and letterboxed by ``Camera.scaled_to``; the smallest integer box enclosing
    the scaled one, inside the image."""
    from gizmo_gym.render.camera import Camera

    _, (x0, y0, nw, nh) = Camera(frame.K, frame.cam_to_world, frame.width, frame.height).scaled_to(size)
    sx, sy = nw / frame.width, nh / frame.height
    x1, y1, x2, y2 = (float(v) for v in frame.box2d)
    lo = [np.floor(x0 + sx * x1 + 1e-9), np.floor(y0 + sy * y1 + 1e-9)]  # 1e-9: 19.999999 is pixel 20
    hi = [np.ceil(x0 + sx * x2 - 1e-9), np.ceil(y0 + sy * y2 - 1e-9)]
    return [int(min(max(v, 0), size)) for v in lo + hi]


def _plain(value):
    """A NumPy scalar as the Python ``int`` / ``bool`` it holds (option values may come from arrays)."""
    return value.item() if isinstance(value, np.generic) else value


def _ascii(s: str) -> str:
    """Printable-ASCII form of a text (the prompt space's charset); other characters are escaped."""
    out = s.encode("ascii", "backslashreplace").decode("ascii")
    return "".join(ch if ch in TEXT_CHARSET else repr(ch)[1:-1] for ch in out)


