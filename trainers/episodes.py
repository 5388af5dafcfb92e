"""One evaluation episode: where its task comes from, its initial pose and seed, and the loop that runs it.

The initial pose of task ``k`` under initializer ``j`` is drawn with ``numpy.random.default_rng([seed, k, j])``
(``j`` = position in ``gizmo_gym.tasks.INITIALIZERS``), the same draw as
``gizmo_gym.tasks.stats.initializer_statistics``; the policy's seed is :func:`episode_seed`. An episode
depends only on its (task, initializer, seed), so the order and the process that runs it do not matter.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from gizmo_gym.errors import TaskError

__all__ = ["TaskSource", "initial_pose", "episode_seed", "is_hard", "run_episode", "blank_like", "BLANK_LEVEL", "DEFAULT_NUM_GENERATED"]

#: Tasks of a generated source when ``num`` is not given.
DEFAULT_NUM_GENERATED = 20


class TaskSource:
    """Indexable tasks of a run, rebuilt cheaply in each worker from ``(tasks, real, num)``.

    Args:
        tasks: a task directory, a generation YAML, or None (embedded default generator).
        real: ``"ycbv"`` or a directory of real tasks (overrides ``tasks``).
        num: ``num`` tasks from ``first`` on (None: the rest of a directory or of the real frames; 20 generated).
        seed: seed of the YCB-Video loader.
        first: index of the first task: task ``k`` of this source is task ``first + k`` of the directory or
            real set, or the generated task of seed ``first + k`` (a disjoint split of the same family, e.g. a
            validation split next to the test tasks ``0 .. num - 1``).
    """

    def __init__(self, tasks: str | None = None, real: str | None = None, num: int | None = None, seed: int = 0,
                 first: int = 0):
        from gizmo_gym import tasks as T

        self._list = None
        self._gen = None
        self.first = int(first)
        if real is not None:
            if real == "ycbv":
                from gizmo_gym.tasks.real import default_ycbv_root, load_ycbv_tasks

                root = default_ycbv_root()
                if not (root / "data").is_dir():
                    raise TaskError(f"real: no YCB-Video frames at {root}")
                self._list = load_ycbv_tasks(root, seed=seed)
            else:
                self._list = T.TaskSet(real)
            self.name = f"real:{real}"
        elif tasks is not None and Path(tasks).is_dir():
            self._list = T.TaskSet(tasks)
            self.name = str(tasks)
        elif tasks is not None:
            self._gen = T.TaskGenConfig.from_yaml(tasks)
            self.name = f"generated:{tasks}"
        else:
            self._gen = T.default_config()
            self.name = "generated:default"
        if self._list is not None:
            n = len(self._list) - self.first
            if len(self._list) == 0:
                raise TaskError(f"tasks: no task files in {tasks or real}")
            if n <= 0:
                raise TaskError(f"first_task: {self.first} is past the last of the {len(self._list)} tasks of {tasks or real}")
            self.num = n if num is None else min(int(num), n)
        else:
            self.num = DEFAULT_NUM_GENERATED if num is None else int(num)

    def __len__(self) -> int:
        return self.num

    def __getitem__(self, k: int):
        if not 0 <= k < self.num:
            raise IndexError(k)
        if self._list is not None:
            return self._list[self.first + k]
        from gizmo_gym.tasks import generate_task

        return generate_task(self._gen, self.first + k)


def initial_pose(task, k: int, name: str, seed: int):
    """``(x0, initializer)`` of task ``k`` under initializer ``name`` (the draw of
    ``tasks.stats.initializer_statistics``); ``"stored"`` gives the task's own ``x0`` and initializer."""
    from gizmo_gym.tasks import INITIALIZERS, initial_pose_for_task

    if name == "stored":
        return task.initial, task.initializer
    j = INITIALIZERS.index(name)
    return initial_pose_for_task(task, name, np.random.default_rng([seed, k, j])), name


def episode_seed(seed: int, k: int, j: int) -> int:
    """The policy's seed for task ``k`` from the ``j``-th requested initializer."""
    return int(np.random.SeedSequence([seed, k, j, 1]).generate_state(1)[0])


def is_hard(task, initial_metrics: dict, rot_deg: float, add_rel: float) -> bool:
    """The paper's hard subset (Table 6): an asymmetric object whose initial pose has a rotation error above
    ``rot_deg`` or an ADD-SB above ``add_rel`` of the diameter."""
    return task.symmetry is None and (initial_metrics["rotation_error_deg"] > rot_deg
                                      or initial_metrics["add_sb_rel"] > add_rel)


def _metrics(info: dict) -> dict:
    return {k: float(v) for k, v in info["metrics"].items()}


BLANK_LEVEL = 128
"""Grey level of the constant image that replaces every image under ``blank_images``."""


def blank_like(image):
    """A constant grey image of the same size and mode as the PIL ``image``."""
    from PIL import Image

    return Image.new(image.mode, image.size, (BLANK_LEVEL,) * len(image.getbands()))


def run_episode(env, policy, task, x0, initializer: str, seed: int, *, record_observations: bool = False,
                keep=None, blank_images: bool = False) -> dict | None:
    """Run one episode to its end and return its record (plain Python, JSON-serialisable).

    Args:
        env: a ``GizmoPlacement-v0`` env (``gizmo_gym.env_config.make_env``) with ``initializer`` None:
            ``x0`` is given here.
        policy: a :class:`trainers.policies.Policy`.
        task: the task; ``x0`` its initial pose under ``initializer``.
        seed: reset seed of the env and the policy.
        record_observations: keep every observation (for the report's re-rendered samples).
        keep: optional ``keep(initial_metrics) -> bool``; when False the episode is skipped (returns None).
        blank_images: replace every image the policy sees by a constant grey image of the same size (the
            control for "does the policy use its images"); the env, its metrics and recorded observations are
            unchanged.

    Returns:
        A dict with the task's identity, ``initial_pose`` / ``final_pose``, ``initial_metrics`` /
        ``final_metrics``, ``turn_metrics`` (after each turn), ``actions`` (texts) and ``action_info``,
        ``turns``, ``stopped``, ``invalid_actions``, ``reward``; plus ``observations`` when recorded.
    """
    from trainers.policies import PolicyInput

    needs_images = getattr(policy, "needs_images", True)
    obs, info = env.reset(seed=seed, options={"task": task.with_initial(x0, initializer)})
    initial = _metrics(info)
    if keep is not None and not keep(initial):
        return None
    policy.reset(seed)
    observations, actions, action_info, turn_metrics = [obs], [], [], []
    reward, terminated, truncated = 0.0, False, False
    t0 = time.perf_counter()
    while not (terminated or truncated):
        if needs_images:
            conv = env.unwrapped.conversation(observations, actions)
            images = [blank_like(im) for im in conv["images"]] if blank_images else conv["images"]
            pin = PolicyInput(conv["messages"], images, info, env)
        else:
            pin = PolicyInput([], [], info, env)
        text = policy.act(pin)
        obs, reward, terminated, truncated, info = env.step(text)
        actions.append(text)
        a = info["action"]
        action_info.append({"name": a["name"], "valid": a["valid"], "reason": a["reason"]})
        turn_metrics.append(_metrics(info))
        if needs_images or record_observations:
            observations.append(obs)
    rec = {
        "task_id": task.task_id, "dataset": task.dataset, "category": task.category, "mismatch": task.mismatch,
        "symmetric": task.symmetry is not None, "initializer": initializer, "seed": int(seed),
        "initial_pose": x0.to_dict(), "final_pose": info["pose"],
        "initial_metrics": initial, "final_metrics": _metrics(info), "turn_metrics": turn_metrics,
        "actions": actions, "action_info": action_info, "turns": len(actions),
        "stopped": bool(action_info[-1]["valid"] and action_info[-1]["name"] == "stop"),
        "invalid_actions": int(sum(not a["valid"] for a in action_info)), "truncated": bool(truncated),
        "reward": float(reward), "wall_s": time.perf_counter() - t0,
    }
    if record_observations:
        rec["observations"] = observations
    return rec
