"""trainers.grpo's multi-turn GRPO recipe on scripted episodes with known rewards (tests/trainers/scripted_env.py):
group-centred advantages on every action token and no env token, advantage 0 for unfilled groups, incomplete
rollouts rejected and refilled from fresh seeds, and ``train()`` end to end with held-out numbers and resume.

The policy is the tiny random-init VLM generating real tokens; only the env is scripted, so the rewards (and
which rollouts outgrow the token budget) are known while the advantage, batching and loss code is the real one.
"""

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from scripted_env import ScriptedEnvFactory  # noqa: E402

from trainers import grpo  # noqa: E402
from trainers.grpo import HELD_OUT_SEED_BASE, GRPORunConfig, build_trainer, task_seed_dataset  # noqa: E402
from trainers.recipe import dapo_loss, tis_weights  # noqa: E402
from trainers.rollouts import refill_seed  # noqa: E402

BUDGET = 200  # max_completion_length: a normal 2-turn rollout uses ~50 tokens, the scripted long prompt ~600


def _cfg(model_dir, out, **kw):
    base = dict(model=str(model_dir), output_dir=str(out), iterations=1, prompts_per_iteration=2, num_generations=2,
                per_device_train_batch_size=4, max_new_tokens_per_turn=4, max_completion_length=BUDGET,
                max_sampling_rounds=1, learning_rate=1e-4, resume=False, save_steps=1000)
    base.update(kw)
    return GRPORunConfig(**base)


def _trainer(cfg, envs):
    trainer = build_trainer(cfg, env_factory=envs)
    trainer.model.train()
    trainer.current_gradient_accumulation_steps = trainer.args.gradient_accumulation_steps
    return trainer


def _batch(trainer, seeds):
    """One collected batch for these dataset task seeds (K rows each), through the trainer's own entry point."""
    rows = [{"prompt": [], "task_seed": s} for s in seeds for _ in range(trainer.num_generations)]
    return trainer._generate_and_score_completions(rows)


def _token_grads(trainer, batch, logps=None):
    """The trainer's loss and d loss / d log π(token) at every completion position, with ``logps`` (default: the
    batch's own old log-probs, i.e. ratio 1) standing in for the policy forward's log-probs."""
    leaf = (batch["old_per_token_logps"] if logps is None else logps).detach().clone().requires_grad_(True)
    trainer._get_per_token_logps_and_entropies = lambda *a, **k: (leaf, torch.zeros_like(leaf), None)
    try:
        loss = trainer._compute_loss(trainer.model, batch)
    finally:
        del trainer._get_per_token_logps_and_entropies
    loss.backward()
    return loss.detach(), leaf.grad


def _action_mask(batch):
    return batch["completion_mask"] * batch["tool_mask"]


def _tis(batch):
    return tis_weights(batch["old_per_token_logps"], batch["sampling_per_token_logps"],
                       _action_mask(batch).float(), clip_max=2.0)


def test_mixed_group_advantages_are_centred_unscaled_and_reach_every_action_token_only(tiny_vlm_dir, tmp_path):
    s0, s1 = task_seed_dataset(2, 0)["task_seed"]
    rewards = {s0: [0.0, 0.5, 1.125], s1: [0.625, 0.75, 0.75]}
    turns = {s0: [2, 1, 2], s1: [1, 2, 2]}  # unequal lengths: padding and env turns in some rows only
    envs = ScriptedEnvFactory(lambda seed, k, _: (turns[seed][k], rewards[seed][k], None), k=3)
    trainer = _trainer(_cfg(tiny_vlm_dir, tmp_path / "out", num_generations=3, per_device_train_batch_size=6,
                            system_prompt="Place the asset."), envs)
    batch = _batch(trainer, [s0, s1])
    tok = trainer.processing_class.tokenizer
    opening = "<|im_start|>system\nPlace the asset.<|im_end|>\n<|im_start|>user\nTurn 1 of "
    for ids, real in zip(batch["prompt_ids"], batch["prompt_mask"] == 1):  # each prompt opens with the configured one
        assert tok.decode(ids[real].tolist()).startswith(opening)

    # r_i - mean(group): not divided by the group std (0.56 and 0.07 here), not centred on the batch mean
    expected = torch.tensor([0.0, 0.5, 1.125, 0.625, 0.75, 0.75]) - torch.tensor([13 / 24] * 3 + [17 / 24] * 3)
    assert torch.allclose(batch["advantages"], expected, atol=1e-6)
    assert trainer._metrics["train"]["dynamic_sampling/unfilled_groups"] == [0.0]

    # the env's next prompt (tool_mask 0) sits in exactly the 2-turn rollouts, and no env text is in the actions
    for i, n in enumerate(turns[s0] + turns[s1]):
        ids, real, tool = batch["completion_ids"][i], batch["completion_mask"][i] == 1, batch["tool_mask"][i]
        env_text = tok.decode(ids[real & (tool == 0)].tolist())
        action_text = tok.decode(ids[real & (tool == 1)].tolist())
        assert ("<|im_start|>user\nTurn 2 of 2." in env_text) == (n == 2) and (env_text == "") == (n == 1)
        assert "<|im_start|>user" not in action_text and "Turn 2 of 2." not in action_text
    mask = _action_mask(batch)
    w = _tis(batch)

    # ratio 1: d loss / d log π = -A_i * w_t / (action tokens in the batch) on every action token, 0 elsewhere
    loss, grad = _token_grads(trainer, batch)
    assert torch.allclose(grad, -expected[:, None] * w * mask / mask.sum(), atol=1e-7)
    assert torch.all(grad[mask == 0] == 0) and torch.all(grad[mask == 1] != 0)
    assert loss.item() == pytest.approx(dapo_loss(batch["old_per_token_logps"], batch["old_per_token_logps"],
                                                  expected, mask, token_weights=w).item(), abs=1e-7)

    # ratios from 0.5 to 2 (both clips active): the loss and its token gradients are the recipe's DAPO loss
    g = torch.Generator().manual_seed(1)
    logps = batch["old_per_token_logps"] + (torch.rand(mask.shape, generator=g) * 1.4 - 0.7)
    loss, grad = _token_grads(trainer, batch, logps)
    ref_leaf = logps.clone().requires_grad_(True)
    ref = dapo_loss(ref_leaf, batch["old_per_token_logps"], expected, mask, 0.2, 0.28, 3.0, token_weights=w)
    ref.backward()
    assert loss.item() == pytest.approx(ref.item(), rel=1e-5)
    assert torch.allclose(grad, ref_leaf.grad, atol=1e-7)
    assert torch.all(grad[(batch["completion_mask"] == 1) & (batch["tool_mask"] == 0)] == 0)
    with_env = dapo_loss(logps, batch["old_per_token_logps"], expected, batch["completion_mask"], token_weights=w)
    assert abs(with_env.item() - loss.item()) > 1e-3  # the env tokens would matter if they were in the loss


def test_an_image_window_trains_each_turn_on_the_context_it_was_sampled_from(tiny_vlm_dir, tmp_path):
    from trainers.generation import image_inputs

    s0, s1 = task_seed_dataset(2, 0)["task_seed"]
    rewards = {s0: [0.0, 0.5, 1.125], s1: [0.625, 0.75, 0.75]}
    turns = {s0: [3, 1, 2], s1: [1, 2, 2]}  # 11 turn samples in all
    envs = ScriptedEnvFactory(lambda seed, k, _: (turns[seed][k], rewards[seed][k], None), k=3, window=1)
    # 6 rollouts in micro-batches of 3: TRL cuts the rows into 2 equal parts, so 11 rows are padded to 12
    trainer = _trainer(_cfg(tiny_vlm_dir, tmp_path / "out", num_generations=3, per_device_train_batch_size=3), envs)
    assert trainer.args.steps_per_generation == 2
    seen = []  # every context the sampler was given: (prompt ids, images)
    sample = trainer.collector.generate_turn

    def recording(rollouts):
        seen.extend((list(r.ids), list(r.images)) for r in rollouts)
        return sample(rollouts)

    trainer.collector.generate_turn = recording
    batch = _batch(trainer, [s0, s1])
    n_turns = turns[s0] + turns[s1]
    assert len(seen) == sum(n_turns) == 11 and len(batch["prompt_ids"]) == 12
    # rows are rollout-major, turn-minor; the sampler saw turn t of every active rollout at call t
    active = [[i for i, n in enumerate(n_turns) if n > t] for t in range(3)]
    order = [(i, t) for t in range(3) for i in active[t]]
    context = {it: seen[j] for j, it in enumerate(order)}
    rows = [(i, t) for i, n in enumerate(n_turns) for t in range(n)]
    tok = trainer.processing_class.tokenizer
    for row, (i, t) in enumerate(rows):
        prompt = batch["prompt_ids"][row][batch["prompt_mask"][row] == 1].tolist()
        assert prompt == context[(i, t)][0]  # the exact tokens the sampler continued
        real = batch["completion_mask"][row] == 1
        assert torch.all(batch["tool_mask"][row][real] == 1)  # a turn sample holds sampled tokens only
        text = tok.decode(prompt)
        assert text.count("(images of this turn omitted)") == t and f"Turn {t + 1} of " in text
    assert batch["num_images"] == [1] * 12  # the window: the newest observation's image only, at every turn
    pixels, _ = image_inputs(trainer.processing_class, [im for i, t in rows for im in context[(i, t)][1]]
                             + context[rows[-1]][1], {})
    assert torch.equal(batch["pixel_values"].cpu(), pixels)  # each row's images are the ones the sampler saw

    # every turn carries its rollout's group-centred advantage; the padding row carries nothing
    per_rollout = torch.tensor([0.0, 0.5, 1.125, 0.625, 0.75, 0.75]) - torch.tensor([13 / 24] * 3 + [17 / 24] * 3)
    expected = torch.cat([per_rollout[i:i + 1] for i, _ in rows] + [torch.zeros(1)])
    assert torch.allclose(batch["advantages"], expected, atol=1e-6)
    mask = _action_mask(batch)
    assert int(mask[-1].sum()) == 0 and torch.equal(batch["completion_ids"][-1], batch["completion_ids"][-2])
    assert int(batch["num_items_in_batch"]) == int(mask.sum()) == int(mask[:11].sum())
    loss, grad = _token_grads(trainer, batch)
    assert torch.allclose(grad, -expected[:, None] * _tis(batch) * mask / mask.sum(), atol=1e-7)
    m = trainer._metrics["train"]
    assert m["rollout/turns_mean"] == [sum(n_turns) / 6] and m["rollout/images_per_rollout"] == [sum(n_turns) / 6]


def test_unfilled_groups_carry_advantage_zero_and_no_gradient(tiny_vlm_dir, tmp_path):
    s0, s1 = task_seed_dataset(2, 0)["task_seed"]
    plans = {s0: [(2, 0.5, None), (1, 1.0, None)],
             s1: [(1, 0.75, None), (2, 1.125, 1)]}  # s1's second rollout outgrows the budget after its 1st action
    envs = ScriptedEnvFactory(lambda seed, k, _: plans[seed][k], k=2)
    trainer = _trainer(_cfg(tiny_vlm_dir, tmp_path / "out", max_sampling_rounds=1), envs)
    batch = _batch(trainer, [s0, s1])

    m = trainer._metrics["train"]
    assert m["dynamic_sampling/rejected_incomplete"] == [1.0] and m["dynamic_sampling/unfilled_groups"] == [1.0]
    # the filler group's rewards differ (0.75 and 0 for the cut rollout): centring alone would give it +-0.375
    assert torch.allclose(batch["advantages"], torch.tensor([-0.25, 0.25, 0.0, 0.0]))
    mask = _action_mask(batch)
    assert mask[2:].sum() > 0  # the filler rows do hold action tokens
    loss, grad = _token_grads(trainer, batch)
    assert torch.all(grad[2:] == 0)
    w = _tis(batch)
    assert torch.allclose(grad[:2], torch.tensor([[0.25], [-0.25]]) * w[:2] * mask[:2] / mask.sum(), atol=1e-7)
    g = torch.Generator().manual_seed(2)
    _, grad = _token_grads(trainer, batch, batch["old_per_token_logps"] + torch.rand(mask.shape, generator=g) - 0.5)
    assert torch.all(grad[2:] == 0)  # at any ratio


def test_incomplete_rollouts_reject_their_group_and_refills_use_fresh_seeds(tiny_vlm_dir, tmp_path):
    cfg = _cfg(tiny_vlm_dir, tmp_path / "out", iterations=50, max_sampling_rounds=3)
    s0, s1 = task_seed_dataset(2, 0)["task_seed"]
    plans = {s1: [(1, 0.0, None), (1, 1.0, None)]}
    envs = ScriptedEnvFactory(lambda seed, k, _: plans.get(seed, [(1, 0.0, None)] * 2)[k], k=2)
    trainer = _trainer(cfg, envs)
    f1, f2 = refill_seed(cfg.seed, 1), refill_seed(cfg.seed, 2)  # the first two seeds of the refill stream
    cut = [(1, 0.5, None), (2, 1.125, 1)]  # the second rollout outgrows the budget after its first action
    plans.update({s0: cut, f1: cut, f2: [(2, 0.625, None), (1, 1.125, None)]})

    batch = _batch(trainer, [s0, s1])
    # round 1: the dataset's tasks; s0 is rejected (incomplete) -> round 2: fresh f1, rejected again -> round 3: f2
    assert [s for _, s in envs.resets] == [s0, s0, s1, s1, f1, f1, f2, f2]
    dataset_seeds = set(trainer.train_dataset["task_seed"])
    assert len({s0, s1, f1, f2}) == 4 and not {f1, f2} & dataset_seeds
    assert not {f1, f2} & set(range(HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + 1000))
    m = trainer._metrics["train"]
    assert m["dynamic_sampling/rejected_incomplete"] == [2.0] and m["dynamic_sampling/rejected_same_level"] == [0.0]
    assert m["dynamic_sampling/rounds"] == [3.0] and m["dynamic_sampling/groups_sampled"] == [4.0]
    assert m["dynamic_sampling/unfilled_groups"] == [0.0]
    assert trainer.iteration_log[-1]["rejected"] == {"incomplete": 2, "same_level": 0}
    # the batch is the kept groups s1 and f2, in that order
    assert torch.allclose(batch["advantages"], torch.tensor([-0.5, 0.5, -0.25, 0.25]))

    # the cut rollout itself: not completed, reward 0, stopped inside the budget after one action
    r0, r1 = trainer.collector.rollout_groups([s0])
    assert (r0.completed, r0.reward, r0.turns) == (True, 0.5, 1)
    assert (r1.completed, r1.reward, r1.turns) == (False, 0.0, 1)
    assert len(r1.ids) - r1.prompt_len <= BUDGET


def _weights(model) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_train_writes_held_out_numbers_and_final_and_resumes_the_iteration_count(tiny_vlm_dir, tmp_path,
                                                                                 monkeypatch):
    from transformers import TrainerCallback

    from trainers.models import load_model, load_processor

    held = [HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + 1]
    before = {held[0]: [0.5, 0.625], held[1]: [0.75, 0.875]}  # mean 0.6875
    after = {held[0]: [1.0, 1.125], held[1]: [0.0, 0.5]}  # mean 0.65625

    def plan(seed, k, history):
        if seed in held:  # the held-out reward tells whether a training episode came before it
            trained = any(s not in held for _, s in history)
            return (1, (after if trained else before)[seed][k], None)
        return [(2, 0.5, None), (1, 1.0, None)][k]

    built, starts = [], []  # each run's trainer, and the weights its optimisation starts from

    class AtTrainBegin(TrainerCallback):
        def on_train_begin(self, args, state, control, model=None, **kwargs):
            starts.append(_weights(model))

    def spy(*args, **kwargs):  # the real build_trainer, observed
        trainer = real_build(*args, **kwargs)
        trainer.add_callback(AtTrainBegin())
        built.append(trainer)
        return trainer

    real_build = grpo.build_trainer
    monkeypatch.setattr(grpo, "build_trainer", spy)
    out = tmp_path / "run"
    cfg = dict(prompts_per_iteration=1, per_device_train_batch_size=2, save_steps=1, eval_tasks=2)
    s0, s1 = task_seed_dataset(2, 0)["task_seed"]

    envs = ScriptedEnvFactory(plan, k=2)
    first = grpo.train(_cfg(tiny_vlm_dir, out, iterations=1, **cfg), env_factory=envs)
    written = json.loads((out / "metrics.json").read_text())
    assert written["held_out_reward"] == first["held_out_reward"] == {"tasks": 2, "before": 0.6875, "after": 0.65625}
    # held-out tasks K times each before training, the one training task, the held-out tasks again after
    assert [s for _, s in envs.resets] == [held[0]] * 2 + [held[1]] * 2 + [s0] * 2 + [held[0]] * 2 + [held[1]] * 2
    assert first["global_step"] == written["global_step"] == 2  # 1 iteration x num_iterations 2
    assert [i["global_step"] for i in first["iterations"]] == [0] and first["resumed_from"] is None
    initial = _weights(load_model(str(tiny_vlm_dir)))
    final = _weights(load_model(str(out / "final")))
    assert _same(final, _weights(built[0].model)) and _same(final, _weights(load_model(str(out / "checkpoint-2"))))
    assert _same(starts[0], initial) and not _same(final, initial)
    tok = load_processor(str(out / "final")).tokenizer
    assert tok.get_vocab() == load_processor(str(tiny_vlm_dir)).tokenizer.get_vocab()

    envs = ScriptedEnvFactory(plan, k=2)
    second = grpo.train(_cfg(tiny_vlm_dir, out, iterations=2, resume=True, **cfg), env_factory=envs)
    assert second["resumed_from"] == str(out / "checkpoint-2") and second["global_step"] == 4
    # only the remaining iteration ran, on the dataset's next task, from the checkpoint's weights
    assert [i["global_step"] for i in second["iterations"]] == [2]
    assert [s for _, s in envs.resets if s not in held] == [s1, s1]
    assert _same(starts[1], final)
    losses = [(h["step"], h["loss"]) for h in second["log_history"] if "loss" in h]
    assert [s for s, _ in losses] == [1, 2, 3, 4]
    assert losses[:2] == [(h["step"], h["loss"]) for h in first["log_history"] if "loss" in h]
    assert json.loads((out / "metrics.json").read_text())["global_step"] == 4
