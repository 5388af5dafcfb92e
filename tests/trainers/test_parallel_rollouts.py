"""Parallel rollouts: ``RolloutCollector(workers=N)`` (``GRPORunConfig.rollout_workers``) gives exactly the
in-process rollouts, a group's K envs draw with one renderer (also inside a worker), worker failures reach the
training process, and the trainer wires the option and logs env and generation time.

The real env runs with a scripted policy (fixed action texts per rollout, tokenised by the tiny model's
tokenizer), so the episodes are mixed: a stop at once, an edit then stop, an invalid text, edits until the
token budget cuts the rollout, a ``switch_obs`` (six asset views) then stop.
"""

import dataclasses
import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from scripted_env import ScriptedEnvFactory  # noqa: E402
from worker_envs import CountingEnvFactory, count_renderers, dying_env, failing_env  # noqa: E402

from gizmo_gym.actions import Stop, SwitchObs, UpdatePose, format_action  # noqa: E402
from gizmo_gym.env_config import EnvConfig, make_env  # noqa: E402
from gizmo_gym.errors import ConfigError, TaskError  # noqa: E402
from gizmo_gym.workers import WorkerDied  # noqa: E402
from trainers.generation import Generation  # noqa: E402
from trainers.grpo import GRPORunConfig, build_trainer, task_seed_dataset  # noqa: E402
from trainers.models import load_processor  # noqa: E402
from trainers.rollouts import RolloutCollector  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def env_cfg(tmp_path_factory):
    """The rollout env on three saved tasks of one small scene (configs/eval/tiny_tasks.yaml with the easy variant's
    initial poses, configs/grpo/tasks_easy.yaml, so that rewards are on several levels), 112 px, 3 turns."""
    from gizmo_gym.tasks import TaskGenConfig, generate_task, save_task, task_path

    easy = TaskGenConfig.from_yaml(REPO / "configs" / "grpo" / "tasks_easy.yaml")
    gen = dataclasses.replace(TaskGenConfig.from_yaml(REPO / "configs" / "eval" / "tiny_tasks.yaml"),
                              initializer=easy.initializer, initializer_config=easy.initializer_config)
    out = tmp_path_factory.mktemp("tasks")
    for seed in (0, 1, 2):
        task = generate_task(gen, seed)
        save_task(task, task_path(out, task.task_id))
    return EnvConfig(tasks=str(out), initializer="sam3d", image_size=112, max_turns=3, ortho_axes=("z",))

STOP, TURN, SHIFT, SWITCH = (format_action(a) for a in (Stop(), UpdatePose(rotate={"z": 3.0}),
                                                          UpdatePose(translate={"x": 0.05}), SwitchObs()))
PLANS = [[STOP], [TURN, STOP], ["not an action"], [SHIFT], [SWITCH, STOP]]
"""Rollout j (in the order the policy first sees them) takes PLANS[j % 5], one text per turn (the last repeats)."""


def scripted_policy(tokenizer):
    """``generate_turn`` writing PLANS' texts as the tokenizer's ids; every second turn is 'cut' (not finished)."""
    order = {}

    def generate(rollouts):
        out = []
        for r in rollouts:
            plan = PLANS[order.setdefault(id(r), len(order)) % len(PLANS)]
            text = plan[min(r.turns, len(plan) - 1)]
            ids = tokenizer(text, add_special_tokens=False)["input_ids"]
            out.append(Generation(ids, [-0.25 * (r.turns + 1)] * len(ids), text, r.turns % 2 == 0))
        return out
    return generate


def _record(rollouts) -> list[tuple]:
    return [(r.ids, r.prompt_len, r.mask, r.logps, r.reward, r.completed, r.turns, r.valid, r.stopped,
             [(im.mode, im.size, im.tobytes()) for im in r.images]) for r in rollouts]


def _builds(log: Path) -> dict:
    pids = log.read_text().split() if log.exists() else []
    return {int(p): pids.count(p) for p in set(pids)}


def test_two_workers_give_the_in_process_rollouts_and_a_group_builds_one_renderer(tiny_vlm_dir, env_cfg, tmp_path):
    proc = load_processor(str(tiny_vlm_dir))
    seeds, K = [7919, 7920, 7921], 3  # 3 groups on 2 workers: groups 0 and 2 on worker 0, group 1 on worker 1
    runs = {}
    for workers in (0, 2):
        log = tmp_path / f"renderers_{workers}.txt"
        col = RolloutCollector(CountingEnvFactory(env_cfg, str(log)), proc, scripted_policy(proc.tokenizer),
                               group_size=K, max_new_tokens_per_turn=8, max_completion_length=400,
                               system_prompt="Place the asset.", workers=workers)
        undo = count_renderers(str(log)) if workers == 0 else None
        try:
            rollouts = col.rollout_groups(seeds)
            stats = col.worker_stats()
        finally:
            if undo:
                undo()
            col.close()
        runs[workers] = (_record(rollouts), _builds(log), stats, dict(col.timings), rollouts)
    (local, local_builds, local_stats, local_t, rollouts), (remote, remote_builds, remote_stats, remote_t, _) = \
        runs[0], runs[2]
    assert remote == local  # ids, masks, log-probs, rewards, flags and every image's bytes
    # the episodes are mixed: rewards on several levels, an invalid action, stops, a budget cut
    assert len({r.reward for r in rollouts}) >= 3
    assert [r.valid for r in rollouts].count(False) >= 1 and any(r.stopped for r in rollouts)
    assert any(not r.completed for r in rollouts) and any(r.completed and not r.stopped for r in rollouts)
    assert max(len(r.images) for r in rollouts) > 2 * min(len(r.images) for r in rollouts)
    assert all(r.images[1].tobytes() != r.images[4].tobytes() for r in rollouts if len(r.images) == 6)  # renders move
    prompts = [tuple(r.ids[:r.prompt_len]) for r in rollouts]
    assert prompts == [prompts[g * K] for g in range(3) for _ in range(K)] and len(set(prompts)) == 3  # task per group
    assert "Place the asset." in proc.tokenizer.decode(prompts[0])
    # one renderer per group, in this process and in each worker (for its own groups); K = 3 envs would build 9
    assert local_builds == {os.getpid(): 3}
    assert [s["envs"] for s in remote_stats] == [6, 3]
    assert remote_builds == {remote_stats[0]["pid"]: 2, remote_stats[1]["pid"]: 1}
    assert os.getpid() not in remote_builds and local_stats[0]["pid"] == os.getpid()
    for t in (local_t, remote_t):
        assert t["env_s"] > 0 and t["generate_s"] > 0


def test_a_worker_error_is_raised_in_the_training_process_and_a_dead_worker_is_reported():
    for factory, error, match in ((failing_env, TaskError, "task source 'nowhere'"),
                                  (dying_env, WorkerDied, "rollout_workers=0")):
        col = RolloutCollector(factory, None, lambda rs: [], group_size=2, max_new_tokens_per_turn=4,
                               max_completion_length=64, workers=1)
        with pytest.raises(error, match=match):
            col.rollout_groups([5])
        col.close()
    with pytest.raises(ConfigError, match="workers: expected an integer >= 0, got -1"):
        RolloutCollector(make_env, None, lambda rs: [], group_size=2, max_new_tokens_per_turn=4,
                         max_completion_length=64, workers=-1)


def test_rollout_workers_reach_the_collector_and_the_batch_is_the_same(tiny_vlm_dir, tmp_path):
    with pytest.raises(ConfigError, match="rollout_workers"):
        GRPORunConfig(model="m", output_dir="o", rollout_workers=-1)
    # one worker: the scripted env's images depend on its index in the factory's pool, which is the rollout's slot
    # in one host (two workers would number their own pools; the real env's episodes do not depend on it)
    s0, s1 = task_seed_dataset(2, 0)["task_seed"]
    rewards = {s0: [0.0, 0.5, 1.125], s1: [0.625, 0.75, 1.0]}
    turns = {s0: [2, 1, 2], s1: [1, 2, 2]}
    batches, logs = {}, {}
    for workers in (0, 1):
        cfg = GRPORunConfig(model=str(tiny_vlm_dir), output_dir=str(tmp_path / f"w{workers}"), iterations=1,
                            prompts_per_iteration=2, num_generations=3, per_device_train_batch_size=6,
                            max_new_tokens_per_turn=4, max_completion_length=200, max_sampling_rounds=1,
                            resume=False, save_steps=1000, rollout_workers=workers)
        envs = ScriptedEnvFactory(lambda seed, k, _: (turns[seed][k], rewards[seed][k], None), k=3)
        trainer = build_trainer(cfg, env_factory=envs)
        assert trainer.collector.workers == workers
        trainer.model.train()
        rows = [{"prompt": [], "task_seed": s} for s in (s0, s1) for _ in range(3)]
        try:
            batches[workers] = trainer._generate_and_score_completions(rows)
        finally:
            trainer.collector.close()
        logs[workers] = (trainer.iteration_log[-1], dict(trainer._metrics["train"]))
    for key, value in batches[0].items():
        other = batches[1][key]
        assert (torch.equal(value, other) if isinstance(value, torch.Tensor) else value == other), key
    assert torch.allclose(batches[0]["advantages"], torch.tensor(
        [-0.541667, -0.041667, 0.583333, -0.166667, -0.041667, 0.208333]), atol=1e-5)
    for row, metrics in logs.values():
        assert metrics["time/env_s"] == [row["env_s"]] and metrics["time/generate_s"] == [row["generate_s"]]
        assert 0 < row["env_s"] and 0 < row["generate_s"] and row["env_s"] + row["generate_s"] <= row["rollout_s"]


def test_a_shared_renderer_draws_the_same_observations_and_stays_with_its_owner(env_cfg):
    owner, sharer, alone = (make_env(env_cfg.replace(max_turns=8)).unwrapped for _ in range(3))
    owner.reset(seed=1)
    task = owner.task
    sharer.share_renderer(owner)
    first = [env.reset(seed=1, options={"task": task})[0] for env in (sharer, alone)]
    assert sharer._renderer is owner._renderer and alone._renderer is not owner._renderer
    observations = [first]
    for own_text, text in zip([SHIFT, STOP, None, None], [TURN, SWITCH, SHIFT, TURN]):  # the owner moves in between
        if own_text is not None:
            owner.step(own_text)
        observations.append([env.step(text)[0] for env in (sharer, alone)])
    for shared, own in observations:
        assert shared["prompt"] == own["prompt"] and shared["images"].tobytes() == own["images"].tobytes()
    assert len({o[0]["images"].tobytes() for o in observations}) == len(observations)  # every step drew anew
    # the sharer never releases the owner's renderer: not on its next task (it builds its own), not on close
    gl = owner._renderer._gl
    other = next(i for i in range(owner.num_tasks) if owner.task_source[i].task_id != task.task_id)
    sharer.reset(seed=2, options={"task": other})
    assert sharer._renderer is not owner._renderer and owner._renderer._gl is gl and gl is not None
    sharer.share_renderer(owner)
    sharer.close()
    assert owner._renderer._gl is gl
    with pytest.raises(ConfigError, match=r"share_renderer: .*\(image_size\)"):
        make_env(env_cfg.replace(image_size=64, max_turns=8)).unwrapped.share_renderer(owner)
