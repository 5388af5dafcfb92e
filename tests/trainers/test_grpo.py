"""trainers.grpo: configs, the loss TRL computes vs the recipe, rollout/trainer token consistency, and
(slow) a whole tiny run from SFT warm start to rising reward on the easy task variant."""

from pathlib import Path

import pytest
import torch

from trainers.chat import END_OF_TURN
from trainers.common import apply_overrides
from trainers.config import ConfigError, load_config
from trainers.grpo import HELD_OUT_SEED_BASE, GRPORunConfig, RolloutEnvConfig, build_trainer, task_seed_dataset
from trainers.recipe import dapo_loss, tis_weights
from trainers.rollouts import dataset_task_seeds, held_out_seeds, refill_seed

REPO = Path(__file__).resolve().parents[2]
EASY = str(REPO / "configs" / "grpo" / "tasks_easy.yaml")


def test_configs_carry_the_paper_values():
    gpu = load_config(REPO / "configs" / "grpo" / "qwen2_5_vl_3b.yaml", GRPORunConfig)
    assert gpu.prompts_per_iteration >= 40 and gpu.prompts_per_iteration * gpu.num_generations >= 320
    assert gpu.num_generations == 8 and gpu.temperature == 0.7 and gpu.num_iterations == 2
    assert gpu.env.max_turns == 12 and gpu.env.num_views == 4 and gpu.env.invalid_action == "terminate"
    # clip-higher, dual clip and TIS with vLLM log-probs, at the recipe's values (TRAINING_NOTES.md)
    assert (gpu.epsilon, gpu.epsilon_high, gpu.delta, gpu.tis, gpu.tis_clip, gpu.use_vllm) == \
        (0.2, 0.28, 3.0, True, 2.0, True)
    tiny = load_config(REPO / "configs" / "grpo" / "tiny.yaml", GRPORunConfig)
    assert tiny.num_generations == 8 and tiny.max_steps == tiny.iterations * 2
    assert (tiny.epsilon, tiny.epsilon_high, tiny.delta, tiny.tis, tiny.tis_clip) == (0.2, 0.28, 3.0, True, 2.0)
    with pytest.raises(ConfigError):
        GRPORunConfig(model="m", output_dir="o", prompts_per_iteration=3, num_generations=8,
                      per_device_train_batch_size=16)


def test_env_options_come_from_env_config_with_the_rl_defaults(tmp_path):
    tiny = load_config(REPO / "configs" / "grpo" / "tiny.yaml", GRPORunConfig)
    assert tiny.system_prompt.startswith("Align the asset.") and tiny.env.max_turns == 3
    assert (tiny.env.initializer, tiny.env.task_config, tiny.env.image_size) == \
        ("sam3d", "configs/grpo/tasks_easy.yaml", 112)
    # an env mapping that leaves them out keeps the RL defaults; the other options are EnvConfig's
    part = tmp_path / "part.yaml"
    part.write_text("model: m\noutput_dir: o\nenv:\n  max_turns: 5\n")
    env = load_config(part, GRPORunConfig).env
    assert (env.initializer, env.exclude_symmetric, env.max_turns, env.image_size, env.ortho, env.num_views) == \
        ("random", True, 5, 448, True, 1)
    assert GRPORunConfig(model="m", output_dir="o").env == env.replace(max_turns=12)
    part.write_text("model: m\noutput_dir: o\nenv:\n  system_prompt: hi\n")  # the env's conversation option
    assert load_config(part, GRPORunConfig).env.system_prompt == "hi"
    part.write_text("model: m\noutput_dir: o\nsystem_prompt: ho\nenv:\n  system_prompt: hi\n")
    with pytest.raises(ConfigError, match="env.system_prompt"):
        load_config(part, GRPORunConfig)
    part.write_text("model: m\noutput_dir: o\nenv:\n  image_history: 2\n")  # per-turn samples (test_grpo_recipe)
    assert load_config(part, GRPORunConfig).env.image_history == 2
    part.write_text("model: m\noutput_dir: o\nenv:\n  image_history: 0\n")
    with pytest.raises(ConfigError, match=r"env\.image_history: expected an integer >= 1 or null, got 0"):
        load_config(part, GRPORunConfig)


def test_set_overrides_are_typed_and_checked():
    cfg = GRPORunConfig(model="m", output_dir="o", system_prompt="p")
    out = apply_overrides(cfg, ["learning_rate=3e-4", "iterations=7", "env={max_turns: 4, image_size: 64}",
                                "system_prompt=null"])
    assert (out.learning_rate, out.iterations, out.system_prompt) == (3e-4, 7, None)
    assert (out.env.max_turns, out.env.image_size, out.env.exclude_symmetric) == (4, 64, True)
    assert cfg.learning_rate == 1e-6 and cfg.system_prompt == "p"  # the input config is left as it was
    with pytest.raises(ConfigError, match="learning_rat"):
        apply_overrides(cfg, ["learning_rat=0.1"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(cfg, ["iterations"])
    with pytest.raises(ConfigError, match="iterations"):
        apply_overrides(cfg, ["iterations=many"])


def test_the_three_task_seed_streams():
    assert task_seed_dataset(3, 1)["task_seed"] == [15838, 15839, 15840]  # 7919 * (1 + 1) + i
    assert [refill_seed(0, 1), refill_seed(2, 5)] == [1_000_004, 3_000_014]  # 1_000_003 * (s + 1) + j
    assert held_out_seeds(2) == [HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + 1] == [555_000, 555_001]
    # the documented bounds keep them apart: dataset below the held-out seeds, refills above both
    for seed, n_tasks in ((0, 547_081), (68, 8_589)):
        dataset = dataset_task_seeds(seed, n_tasks)
        assert max(dataset) < HELD_OUT_SEED_BASE and max(held_out_seeds(445_003)) < refill_seed(seed, 1)
    assert max(dataset_task_seeds(68, 8_590)) == HELD_OUT_SEED_BASE  # one more task would meet it


def _small_cfg(tiny_vlm_dir, tmp_path, **kw):
    base = dict(model=str(tiny_vlm_dir), output_dir=str(tmp_path / "grpo"), iterations=1, prompts_per_iteration=1,
                num_generations=2, per_device_train_batch_size=2, max_new_tokens_per_turn=4,
                max_completion_length=1024, max_sampling_rounds=1, learning_rate=1e-4, resume=False,
                env=RolloutEnvConfig(initializer="sam3d", max_turns=2, image_size=56, ortho=False,
                                     invalid_action="reject", task_config=EASY))
    base.update(kw)
    return GRPORunConfig(**base)


def test_trl_loss_equals_the_recipe_with_tis(tiny_vlm_dir, tmp_path):
    trainer = build_trainer(_small_cfg(tiny_vlm_dir, tmp_path, delta=3.0), env_factory=lambda: None)
    trainer.current_gradient_accumulation_steps = trainer.args.gradient_accumulation_steps
    g = torch.Generator().manual_seed(0)
    prompt_ids = torch.randint(10, 500, (2, 6), generator=g)
    completion_ids = torch.randint(10, 500, (2, 5), generator=g)
    completion_mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]])
    tool_mask = torch.tensor([[1, 1, 0, 1, 1], [1, 1, 1, 1, 1]])  # an env token in row 0
    mask = completion_mask * tool_mask
    with torch.no_grad():
        logps, _, _ = trainer._get_per_token_logps_and_entropies(
            trainer.model, torch.cat([prompt_ids, completion_ids], 1),
            torch.cat([torch.ones_like(prompt_ids), completion_mask], 1), 5)
    # hand-made behaviour and sampler log-probs: ratios from 0.5 to 4 exercise both clips and the dual clip
    old = logps - torch.log(torch.tensor([[0.5, 1.0, 1.3, 4.0, 1.1], [0.9, 2.5, 1.0, 1.0, 1.0]]))
    sampler = old + torch.tensor([[0.0, -1.2, 0.0, 0.3, 0.0], [0.1, 0.0, 0.0, 0.0, 0.0]])
    adv = torch.tensor([1.0, -1.0])
    inputs = {"prompt_ids": prompt_ids, "prompt_mask": torch.ones_like(prompt_ids), "completion_ids": completion_ids,
              "completion_mask": completion_mask, "tool_mask": tool_mask, "advantages": adv,
              "old_per_token_logps": old, "sampling_per_token_logps": sampler, "num_items_in_batch": mask.sum()}
    loss = trainer._compute_loss(trainer.model, inputs)
    w = tis_weights(old, sampler, mask.float(), clip_max=2.0)
    assert w.max() == 2.0 and w.min() < 1.0  # truncation and down-weighting both occur
    expected = dapo_loss(logps, old, adv, mask, epsilon_low=0.2, epsilon_high=0.28, delta=3.0, token_weights=w)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-4, abs=1e-6)
    no_tis = dapo_loss(logps, old, adv, mask, delta=3.0)
    assert abs(no_tis.item() - expected.item()) > 1e-3  # the TIS weights really enter the loss


def test_rollouts_are_trained_on_exactly_what_was_sampled(tiny_vlm_dir, tmp_path):
    trainer = build_trainer(_small_cfg(tiny_vlm_dir, tmp_path))
    trainer.model.train()
    rows = [dict(trainer.train_dataset[0]) for _ in range(2)]
    out = trainer._generate_and_score_completions(rows)
    # the default env factory is make_env(cfg.env): gymnasium.make's wrappers around the configured env
    env, wrappers = trainer.collector.envs(1)[0], []
    while hasattr(env, "env"):
        wrappers.append(type(env).__name__)
        env = env.env
    assert wrappers == ["OrderEnforcing", "PassiveEnvChecker"]
    core = trainer.collector.envs(1)[0].unwrapped
    assert (core.max_turns, core.image_size, core.ortho_axes, core.invalid_action, core.initializer,
            core.exclude_symmetric) == (2, 56, (), "reject", "sam3d", True)
    tok = trainer.processing_class.tokenizer
    image_token = trainer.model.config.image_token_id
    # every image placeholder has its image: 56 px -> 4 tokens each, and the prompt + completion hold them all
    ids = torch.cat([out["prompt_ids"], out["completion_ids"]], 1)
    assert int((ids == image_token).sum()) == int(out["image_grid_thw"].prod(-1).sum()) // 4
    assert out["num_images"] == [4, 4]  # 2 images on each of the 2 turns (invalid_action="reject" keeps going)
    for i in range(2):
        real = out["completion_mask"][i].bool()
        env_part = tok.decode(out["completion_ids"][i][real & (out["tool_mask"][i] == 0)].tolist())
        assert "Turn 2 of 2" in env_part and "rejected" in env_part  # the env's next prompt, masked from the loss
        assert env_part.startswith(END_OF_TURN + "\n<|im_start|>user\n")  # the capped turn is closed first
        assert int(out["tool_mask"][i][real].sum()) == 8  # two capped turns of 4 sampled tokens
    # the trainer's forward reproduces the sampler's log-probs on the action tokens (TIS weights ~ 1)
    mask = (out["completion_mask"] * out["tool_mask"]).bool()
    diff = (out["old_per_token_logps"] - out["sampling_per_token_logps"])[mask].abs()
    assert diff.max() < 0.05
    m = trainer._metrics["train"]
    # a random model never writes a valid action: both rewards 0, the group is rejected and left unfilled
    assert m["dynamic_sampling/rejected_same_level"] == [1.0] and m["dynamic_sampling/unfilled_groups"] == [1.0]
    assert torch.all(out["advantages"] == 0)


@pytest.mark.slow
def test_tiny_grpo_run_moves_every_parameter_and_raises_reward(tmp_path):
    """SFT warm start on scripted env episodes, then whole GRPO iterations with dynamic sampling on the easy
    task variant: rejections are logged, every trainable parameter moves, the reward of the sampled rollouts
    rises on fixed held-out tasks. Sizes are cut from configs/grpo/tiny.yaml for the slow-test budget (56 px)."""
    from trainers import sft
    from trainers.warmup import ScriptedWarmup, WarmupEnvConfig

    prompt = "Align the asset. Reply with one action tag: update_pose, switch_obs, permute_axis or stop."
    sft_cfg = sft.SFTRunConfig(
        model=f"tiny:{tmp_path / 'tiny'}", dataset=str(tmp_path / "warmup"), output_dir=str(tmp_path / "sft"),
        scripted_warmup=ScriptedWarmup(episodes=32, env=WarmupEnvConfig(task_config=EASY, image_size=56),
                                       system_prompt=prompt),
        learning_rate=1e-3, warmup_steps=5, max_steps=40, per_device_train_batch_size=8, save_steps=1000,
        logging_steps=10, resume=False)
    sft.train(sft_cfg)
    cfg = GRPORunConfig(
        model=str(tmp_path / "sft" / "final"), output_dir=str(tmp_path / "grpo"), iterations=4,
        prompts_per_iteration=2, num_generations=8, per_device_train_batch_size=8, max_new_tokens_per_turn=40,
        max_completion_length=1024, max_sampling_rounds=2, learning_rate=1e-4, save_steps=1000, resume=False,
        env=RolloutEnvConfig(initializer="sam3d", task_config=EASY, max_turns=3, image_size=56, ortho=False),
        system_prompt=prompt)
    trainer = build_trainer(cfg)
    held_out = [HELD_OUT_SEED_BASE + i for i in range(3)]  # fixed tasks, never trained on, K = 8 rollouts each
    reward_before = sum(trainer.sample_rewards(held_out)) / (3 * cfg.num_generations)
    before = {k: p.detach().clone() for k, p in trainer.model.named_parameters() if p.requires_grad}
    trainer.train()
    its = trainer.iteration_log
    assert len(its) == cfg.iterations and trainer.state.global_step == cfg.max_steps
    assert sum(i["rejected"]["same_level"] + i["rejected"]["incomplete"] for i in its) > 0
    still = [k for k, p in trainer.model.named_parameters() if k in before and torch.equal(before[k], p.detach())]
    assert not still, f"trainable parameters that never moved: {still[:5]}"
    reward_after = sum(trainer.sample_rewards(held_out)) / (3 * cfg.num_generations)
    print(f"held-out mean reward {reward_before:.3f} -> {reward_after:.3f}; per iteration (sampled): "
          f"{[round(i['reward_all_sampled'], 3) for i in its]}")
    assert reward_after > reward_before + 0.1
