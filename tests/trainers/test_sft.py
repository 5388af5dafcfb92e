"""trainers.sft: config, masking of injected turns, checkpoint/resume, LoRA, and (slow) learning the syntax."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from fixtures import conversation_dataset, first_turn_prompts  # noqa: E402

from gizmo_gym.actions import ActionError, parse_action  # noqa: E402
from trainers.config import ConfigError, load_config  # noqa: E402
from trainers.sft import SFTRunConfig, build_trainer, train  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def _cfg(tiny_vlm_dir, out, **kw):
    base = dict(model=str(tiny_vlm_dir), dataset="unused", output_dir=str(out), per_device_train_batch_size=4,
                learning_rate=1e-3, warmup_steps=2, logging_steps=1, save_steps=2, report_to="none")
    base.update(kw)
    return SFTRunConfig(**base)


def test_configs_load_and_typos_are_rejected(tmp_path):
    for name in ("tiny.yaml", "qwen2_5_vl_3b.yaml"):
        cfg = load_config(REPO / "configs" / "sft" / name, SFTRunConfig)
        assert cfg.model and cfg.output_dir
    gpu = load_config(REPO / "configs" / "sft" / "qwen2_5_vl_3b.yaml", SFTRunConfig)
    assert gpu.model.startswith("Qwen/") and gpu.bf16
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: x\ndataset: y\noutput_dir: z\nlearning_rat: 0.1\n")
    with pytest.raises(ConfigError, match="learning_rat"):
        load_config(bad, SFTRunConfig)
    bad.write_text("model: x\ndataset: y\noutput_dir: z\nmax_steps: ten\n")
    with pytest.raises(ConfigError, match="max_steps"):
        load_config(bad, SFTRunConfig)


def test_collated_batches_supervise_only_trained_assistant_turns(tiny_vlm_dir, tmp_path):
    ds = conversation_dataset(6, seed=3)
    trainer = build_trainer(_cfg(tiny_vlm_dir, tmp_path / "out", max_steps=1), train_dataset=ds)
    assert_only_trained_turns_supervised(trainer, ds)
    assert any(not m["train"] for row in ds for m in row["messages"] if m["role"] == "assistant")


def assert_only_trained_turns_supervised(trainer, ds, check_injected: bool = True):
    """The collated labels are exactly the train-flagged assistant turns; with ``check_injected``, injected
    turns also stay in the input and outside the labels."""
    tok = trainer.processing_class.tokenizer
    batch = trainer.data_collator([ds[i] for i in range(len(ds))])
    for i, row in enumerate(ds):
        labels = batch["labels"][i]
        supervised = tok.decode(labels[labels != -100].tolist())
        trained = [m["content"][0]["text"] for m in row["messages"] if m["role"] == "assistant" and m["train"] is not False]
        injected = [m["content"][0]["text"] for m in row["messages"] if m["role"] == "assistant" and m["train"] is False]
        assert supervised == "".join(t + "<|im_end|>" for t in trained)
        for text in injected if check_injected else ():
            assert text in tok.decode(batch["input_ids"][i].tolist()) and text not in supervised


def test_checkpoint_resume_and_logged_metrics(tiny_vlm_dir, tmp_path):
    ds = conversation_dataset(16, seed=1)
    out = tmp_path / "run"
    first = train(_cfg(tiny_vlm_dir, out, max_steps=2), train_dataset=ds)
    assert first["global_step"] == 2 and (out / "checkpoint-2").is_dir() and (out / "final" / "config.json").is_file()
    assert len(first["loss_curve"]) == 2
    # the logged share is loss-bearing / attended tokens of each step's batch, replayed here from the seeded loader
    from transformers import set_seed

    replay = build_trainer(_cfg(tiny_vlm_dir, tmp_path / "replay", max_steps=2), train_dataset=ds)
    set_seed(replay.args.seed)
    batches = iter(replay.get_train_dataloader())
    shares = [(b["labels"] != -100).sum().item() / b["attention_mask"].sum().item()
              for b in (next(batches), next(batches))]
    assert first["supervised_token_share"] == pytest.approx(shares) and 0.05 < min(shares) < max(shares) < 0.5
    second = train(_cfg(tiny_vlm_dir, out, max_steps=4), train_dataset=ds)
    assert second["resumed_from"].endswith("checkpoint-2") and second["global_step"] == 4
    # the restored log history carries steps 1-2 from the checkpoint; steps 3-4 are new
    assert len(second["loss_curve"]) == 4 and second["loss_curve"][:2] == pytest.approx(first["loss_curve"])


def test_resume_restores_the_checkpoint_weights(tiny_vlm_dir, tmp_path):
    from trainers.models import load_model

    ds = conversation_dataset(4, seed=4)
    out = tmp_path / "run"
    train(_cfg(tiny_vlm_dir, out, max_steps=1, save_steps=1, warmup_steps=0), train_dataset=ds)
    # resuming at max_steps trains nothing more: final/ must hold exactly the checkpoint's weights
    train(_cfg(tiny_vlm_dir, out, max_steps=1, save_steps=1, warmup_steps=0), train_dataset=ds)
    ckpt, final = load_model(str(out / "checkpoint-1")).state_dict(), load_model(str(out / "final")).state_dict()
    initial = load_model(str(tiny_vlm_dir)).state_dict()
    assert not all(torch.equal(ckpt[k], initial[k]) for k in ckpt)
    assert [k for k in ckpt if not torch.equal(ckpt[k], final[k])] == []


def test_lora_trains_only_the_adapter(tiny_vlm_dir, tmp_path):
    from trainers.sft import LoraSettings

    ds = conversation_dataset(8, seed=2)
    cfg = _cfg(tiny_vlm_dir, tmp_path / "lora", max_steps=2, save_steps=100,
               lora=LoraSettings(enabled=True, r=4, alpha=8, target_modules=["q_proj", "v_proj"]))
    trainer = build_trainer(cfg, train_dataset=ds)
    named = dict(trainer.model.named_parameters())
    trainable = {k for k, p in named.items() if p.requires_grad}
    assert trainable and all("lora_" in k for k in trainable)
    before = {k: p.detach().clone() for k, p in named.items()}
    trainer.train()
    changed = {k for k, p in trainer.model.named_parameters() if not torch.equal(before[k], p.detach())}
    assert {k for k in changed if "lora_B" in k} == {k for k in trainable if "lora_B" in k}
    assert changed <= trainable


def parse_rate(model, processor, prompts, do_sample=False) -> float:
    """Fraction of first-turn generations that ``gizmo_gym.actions.parse_action`` accepts."""
    from trainers.policies import PolicyInput, VLMPolicy

    policy = VLMPolicy(model, processor, do_sample=do_sample, max_new_tokens=40)
    policy.reset(0)
    texts = policy.act_batch([PolicyInput(m, imgs) for m, imgs in prompts])
    ok = 0
    for t in texts:
        try:
            parse_action(t)
            ok += 1
        except ActionError:
            pass
    return ok / len(texts)


@pytest.mark.slow
def test_sft_learns_the_action_syntax(tiny_vlm_dir, tmp_path):
    """Tiny random-init VLM: ~0% parseable actions before, a high greedy parse rate after ~100 steps."""
    train_ds = conversation_dataset(256, seed=10)
    held_out = first_turn_prompts(conversation_dataset(24, seed=99))
    cfg = _cfg(tiny_vlm_dir, tmp_path / "learn", max_steps=100, per_device_train_batch_size=8, warmup_steps=10,
               learning_rate=1e-3, lr_scheduler_type="cosine", save_steps=1000, logging_steps=5)
    trainer = build_trainer(cfg, train_dataset=train_ds)
    model, processor = trainer.model, trainer.processing_class
    processor.tokenizer.padding_side = "left"
    model.eval()
    rate_before = parse_rate(model, processor, held_out)
    before = {k: p.detach().clone() for k, p in model.named_parameters()}
    model.train()
    processor.tokenizer.padding_side = "right"
    trainer.train()
    losses = [h["loss"] for h in trainer.state.log_history if "loss" in h]
    model.eval()
    processor.tokenizer.padding_side = "left"
    rate_after = parse_rate(model, processor, held_out)
    print(f"parse rate {rate_before:.2f} -> {rate_after:.2f}; loss {losses[0]:.3f} -> {losses[-1]:.3f}")
    assert rate_before <= 0.05
    assert rate_after >= 0.8
    assert losses[-1] < 0.5 * losses[0]
    unchanged = [k for k, p in model.named_parameters() if p.requires_grad and torch.equal(before[k], p.detach())]
    assert not unchanged, f"parameters that did not move: {unchanged[:5]}"


@pytest.mark.slow
def test_sft_trains_on_expert_generated_conversations(tiny_vlm_dir, tmp_path):
    """The real data path: a few ``expert.generate`` conversations (with injected turns) load, their injected
    turns get no loss, and a couple of SFT steps run on them."""
    from expert.generate import DataConfig, generate
    from gizmo_gym.env_config import EnvConfig

    cfg = DataConfig(env=EnvConfig(image_size=56, max_turns=4, ortho=False), num=4, seed=0, inject=True,
                     inject_prob=0.6, shard_size=4, image_format="jpeg", workers=1)
    generate(cfg, tmp_path / "expert", progress=False)
    from trainers.sft import load_dataset_dir

    ds = load_dataset_dir(tmp_path / "expert")
    assert len(ds) == 4
    run = train(_cfg(tiny_vlm_dir, tmp_path / "run", dataset=str(tmp_path / "expert"), max_steps=2,
                     per_device_train_batch_size=2, save_steps=100))
    assert run["global_step"] == 2 and all(0 < s < 1 for s in run["supervised_token_share"])
    trainer = build_trainer(_cfg(tiny_vlm_dir, tmp_path / "run2", dataset=str(tmp_path / "expert"), max_steps=1))
    # expert data can repeat an injected action's text in a supervised turn, so only the labels are compared
    assert_only_trained_turns_supervised(trainer, ds, check_injected=False)
