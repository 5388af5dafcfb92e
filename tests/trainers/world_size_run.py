"""One tiny training run per process, for tests/trainers/test_world_size.py (``python`` or ``accelerate launch``).

    python tests/trainers/world_size_run.py grpo OUT MODEL_DIR [--scripted] [--set KEY=VALUE ...]
    python tests/trainers/world_size_run.py sft OUT MODEL_DIR DATASET_DIR [--set KEY=VALUE ...]

``grpo`` trains ``configs/grpo/tiny.yaml`` (``--set`` cuts it down) with the real env, or with ``--scripted`` a
scripted env whose episodes last 3 turns on rank 0 and 1 turn elsewhere, and whose rewards make rank 0 reject
its first group and rank 1 its first two (same-level), so the processes run different numbers of turns and
sampling rounds (held-out task ``i`` has rewards ``i / 8 + j / 16``, one turn). ``sft`` trains
``configs/sft/tiny.yaml`` on ``DATASET_DIR``. Each process writes
``OUT/rank{R}.json``: its TRL batch arguments, a hash of its parameters before and after training, the
GRPO ``iteration_log`` and per sampler call the number of rollouts it got (``generate_calls``), the task seeds
its envs reset on in training, each collected batch's ``num_items_in_batch`` beside this process's own action
tokens, the rewards of ``sample_rewards`` on 3 held-out tasks after training and the seeds it reset on, or
for SFT a hash of each conversation of every micro-batch, its losses and per-parameter sums.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))


def param_hash(model) -> str:
    """sha256 over every parameter's name and float32 bytes, in order."""
    h = hashlib.sha256()
    for name, p in model.named_parameters():
        h.update(name.encode())
        h.update(p.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def scripted_factory(rank: int, k: int):
    """The ``--scripted`` env pool of process ``rank`` (see the module docstring)."""
    from scripted_env import ScriptedEnvFactory

    from gizmo_gym.sharding import SEED_STRIDE
    from trainers.rollouts import HELD_OUT_SEED_BASE

    turns = 3 if rank == 0 else 1
    kept_from = 1 if rank == 0 else 2  # groups before this one (in reset order) are all on one reward level

    def plan(seed, j, history):
        if HELD_OUT_SEED_BASE <= seed < SEED_STRIDE:  # held-out task i: rewards i / 8 + j / 16
            return 1, (seed - HELD_OUT_SEED_BASE) / 8 + j / 16, None
        order = list(dict.fromkeys([s for _, s in history] + [seed]))  # this process's tasks in reset order
        mixed = order.index(seed) >= kept_from
        return turns, (0.25 + 0.5 * j if mixed else 0.5), None

    return ScriptedEnvFactory(plan, k)


def run_grpo(out: Path, model: str, scripted: bool, overrides: list[str]) -> dict:
    from trainers.common import apply_overrides, set_torch_threads
    from trainers.config import load_config
    from trainers.grpo import GRPORunConfig, build_trainer
    from trainers.rollouts import held_out_seeds

    cfg = apply_overrides(load_config(ROOT / "configs/grpo/tiny.yaml", GRPORunConfig),
                          [f"model={model}", f"output_dir={out / 'grpo'}", "init_sft_config=null", "eval_tasks=0",
                           "resume=false", "save_steps=1000", *overrides])
    envs = None
    if scripted:  # the launcher's RANK (the process group starts with the trainer)
        envs = scripted_factory(int(os.environ.get("RANK", "0")), cfg.num_generations)
    set_torch_threads(cfg.torch_threads)
    trainer = build_trainer(cfg, env_factory=envs)
    calls, batches = [], []
    sampler = trainer.collector.generate_turn

    def counted(rollouts):
        calls.append(len(rollouts))
        return sampler(rollouts)

    trainer.collector.generate_turn = counted
    make_batch = trainer._batch_tensors

    def recorded(sampled):
        batch = make_batch(sampled)
        own = (batch["completion_mask"] * batch["tool_mask"]).sum().item()
        batches.append({"num_items_in_batch": batch["num_items_in_batch"].item(), "own_action_tokens": own})
        return batch

    trainer._batch_tensors = recorded
    before = param_hash(trainer.model)
    trainer.train()
    resets = [s for _, s in envs.resets] if envs is not None else None
    training_calls = list(calls)  # sample_rewards below calls the sampler too
    held_out = trainer.sample_rewards(held_out_seeds(3))
    return {"before": before, "after": param_hash(trainer.model), "iteration_log": trainer.iteration_log,
            "generate_calls": training_calls, "batches": batches, "global_step": trainer.state.global_step,
            "resets": resets, "held_out": held_out,
            "held_out_resets": [s for _, s in envs.resets][len(resets):] if envs is not None else None,
            "args": {k: getattr(trainer.args, k) for k in ("steps_per_generation", "gradient_accumulation_steps",
                                                           "generation_batch_size", "per_device_train_batch_size")}}


def run_sft(out: Path, model: str, dataset: str, overrides: list[str]) -> dict:
    from trainers.common import apply_overrides, set_torch_threads
    from trainers.config import load_config
    from trainers.sft import SFTRunConfig, build_trainer

    cfg = apply_overrides(load_config(ROOT / "configs/sft/tiny.yaml", SFTRunConfig),
                          [f"model={model}", f"dataset={dataset}", f"output_dir={out / 'sft'}", "resume=false",
                           "save_steps=1000", "logging_steps=1", "warmup_steps=0", *overrides])
    set_torch_threads(cfg.torch_threads)
    trainer = build_trainer(cfg)
    rows = []
    loss = trainer.compute_loss

    def recorded(model, inputs, *args, **kwargs):
        rows.append([hashlib.sha256(str(ids[mask == 1].tolist()).encode()).hexdigest()[:16]
                     for ids, mask in zip(inputs["input_ids"], inputs["attention_mask"])])
        return loss(model, inputs, *args, **kwargs)

    trainer.compute_loss = recorded
    before = param_hash(trainer.model)
    trainer.train()
    return {"before": before, "after": param_hash(trainer.model), "micro_batches": rows,
            "global_step": trainer.state.global_step,
            "losses": [h["loss"] for h in trainer.state.log_history if "loss" in h],
            "params": {n: p.detach().float().sum().item() for n, p in trainer.model.named_parameters()},
            "args": {k: getattr(trainer.args, k) for k in ("per_device_train_batch_size",
                                                           "gradient_accumulation_steps", "world_size")}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["grpo", "sft"])
    ap.add_argument("out")
    ap.add_argument("model")
    ap.add_argument("dataset", nargs="?")
    ap.add_argument("--scripted", action="store_true")
    ap.add_argument("--set", nargs="*", default=[])
    a = ap.parse_args()
    out = Path(a.out)
    result = (run_grpo(out, a.model, a.scripted, a.set) if a.mode == "grpo"
              else run_sft(out, a.model, a.dataset, a.set))
    from accelerate import PartialState

    state = PartialState()
    result.update(rank=state.process_index, world_size=state.num_processes)
    (out / f"rank{state.process_index}.json").write_text(json.dumps(result, default=float))


if __name__ == "__main__":
    main()
