"""One expert conversation: its task, the (optionally error-injecting) expert's episode in the env, its rows.

Conversation ``i`` depends only on ``(cfg.seed, i)`` (``expert.data_config.conversation_seed``): the task,
the initial pose, the injections and the env reset are all seeded from it.
"""

from __future__ import annotations

import json
import time

import numpy as np

from expert.data_config import DataConfig, conversation_seed

__all__ = ["conversation_task", "rollout_conversation"]


def conversation_task(env, cfg: DataConfig, i: int):
    """Task of conversation ``i`` with its initializer (``cfg.initializers[i mod n]``), deterministic in
    ``(seed, i)``: task ``i mod len`` of the env's ``task_source`` with a fresh ``x0``, or a task generated
    from the env's ``task_config``."""
    import dataclasses

    from gizmo_gym import tasks as T

    base = env.unwrapped
    init = cfg.initializers[i % len(cfg.initializers)]
    seed = conversation_seed(cfg, i)
    if base.task_source is not None:
        task = base.task_source[i % base.num_tasks]
        return task.with_initial(T.initial_pose_for_task(task, init, np.random.default_rng(seed)), init)
    return T.generate_task(dataclasses.replace(base.task_config, initializer=init), seed)


def windowed_rows(base, meta: dict, observations: list, actions: list[str], train: list[bool]) -> list[dict]:
    """The rows of an episode under an image window of ``N = base.image_history`` newest observations, each turn
    trained on exactly the conversation the policy acts from at that turn (what evaluation and GRPO show it):
    turns ``0 .. N-1`` in one conversation (no image is dropped yet), then one row per later turn ``t`` holding
    turns ``0 .. t`` with the window at ``t`` and only its last action trained (``turn: t``). A later turn whose
    action is an injected error (not trained) gives no row."""
    n = base.image_history
    conv = base.conversation(observations[:n], actions[:n], train=train[:n], as_pil=False)
    rows = [{**meta, "messages": conv["messages"], "images": conv["images"], "train": train[:n]}] if any(train[:n]) else []
    for t in range(n, len(actions)):
        if not train[t]:
            continue
        flags = [False] * t + [True]
        conv = base.conversation(observations[:t + 1], actions[:t + 1], train=flags, as_pil=False)
        rows.append({**meta, "turn": t, "messages": conv["messages"], "images": conv["images"], "train": flags})
    return rows


def rollout_conversation(env, cfg: DataConfig, i: int, timings: dict | None = None) -> list[dict]:
    """Roll conversation ``i`` out in ``env`` (built by ``gizmo_gym.make_env(cfg.env)``).

    Args:
        env: the env; reset here with the conversation's seed and task.
        cfg: the data config.
        i: the conversation's index.
        timings: if given, seconds are added under ``task``, ``render``, ``rollout (expert, metrics, parse)``
            and ``convert``.

    Returns:
        The conversation's dataset rows: one; one per visited state with ``history: none``; under an image
        window (``env.image_history``) of an episode longer than it, :func:`windowed_rows`.

    Raises:
        RuntimeError: the expert emitted an action the env rejected (a bug in the expert).
    """
    from expert.inject import InjectingExpert, InjectionConfig
    from expert.policy import ExpertPolicy, nearest_symmetric_target
    from gizmo_gym.actions import Stop, format_action

    t0 = time.perf_counter()
    task = conversation_task(env, cfg, i)
    seed = conversation_seed(cfg, i)
    t1 = time.perf_counter()
    base = env.unwrapped
    r0 = base.render_seconds
    obs, info = env.reset(seed=seed, options={"task": task})
    icfg = InjectionConfig(prob=cfg.inject_prob if cfg.inject else 0.0, max_per_trajectory=cfg.inject_max if cfg.inject else 0)
    policy = InjectingExpert(seed=seed, config=icfg)
    observations, actions, train, turn_metrics, injections, states = [obs], [], [], [info["metrics"]], [], [base.state]
    done = False
    while not done:
        text, injected, log = policy.act(base.state, task.target, info["turns_left"], task.symmetry)
        obs, reward, term, trunc, info = env.step(text)
        if not info["action"]["valid"]:  # the expert's text must always parse; fail loudly if not
            raise RuntimeError(f"expert emitted an invalid action {text!r}: {info['action']['reason']}")
        actions.append(text)
        train.append(not injected)
        turn_metrics.append(info["metrics"])
        states.append(base.state)
        if log:
            injections.append(log)
        done = term or trunc
        if not done:
            observations.append(obs)
    t2 = time.perf_counter()
    meta = {
        "task_id": task.task_id, "dataset": task.dataset, "initializer": task.initializer, "mismatch": task.mismatch,
        "category": task.category, "symmetric": bool(task.symmetry), "seed": seed, "index": i,
        "num_turns": len(actions), "final_reward": float(reward), "stopped": actions[-1] == "<stop>{}</stop>",
        "metrics": json.dumps(turn_metrics), "injections": json.dumps(injections), "actions": actions,
        "final_rotation_error_deg": turn_metrics[-1]["rotation_error_deg"], "final_add_sb_rel": turn_metrics[-1]["add_sb_rel"],
    }
    rows = []
    window = base.image_history
    if cfg.history == "full" and (window is None or len(actions) <= window):  # every turn saw all its images
        conv = base.conversation(observations, actions, train=train, as_pil=False)
        rows.append({**meta, "messages": conv["messages"], "images": conv["images"], "train": train})
    elif cfg.history == "full":  # an image window: each turn trained on the context it is acted from
        rows += windowed_rows(base, meta, observations, actions, train)
    else:  # "none": each visited state alone, labelled with the whole remaining correction (or stop)
        full = ExpertPolicy(seed=seed)
        for t, ob in enumerate(observations):
            st = states[t]
            upd = full.plan_update(st, nearest_symmetric_target(st, task.target, task.symmetry), turns_left=1)
            label = format_action(upd if upd is not None else Stop())
            conv = base.conversation([ob], [label], as_pil=False)
            rows.append({**meta, "turn": t, "messages": conv["messages"], "images": conv["images"], "train": [True]})
    t3 = time.perf_counter()
    if timings is not None:
        timings["task"] = timings.get("task", 0.0) + (t1 - t0)
        render = base.render_seconds - r0
        timings["render"] = timings.get("render", 0.0) + render
        timings["rollout (expert, metrics, parse)"] = timings.get("rollout (expert, metrics, parse)", 0.0) + (t2 - t1 - render)
        timings["convert"] = timings.get("convert", 0.0) + (t3 - t2)
    return rows
