"""Supervised fine-tuning on expert conversations (paper Sec. 2.3.4, Eq. 8): ``python -m trainers.sft --config C``.

Reads a typed :class:`SFTRunConfig` from YAML, loads any image-text-to-text checkpoint (hub id, local path or
``tiny:DIR``), and trains it with TRL's ``SFTTrainer`` on a ``datasets`` dataset of ``messages`` + ``images``
(the format ``expert.generate`` writes). The loss is assistant-only, and assistant turns flagged
``"train": false`` (injected DART errors) are masked by the chat template (:mod:`trainers.chat`), which is
Eq. 8 with ``m_{t,j}`` = action tokens and ``w_t`` = the flag. LoRA through PEFT or full fine-tuning;
checkpoints every ``save_steps`` and resume from the last one in ``output_dir``; the log carries the loss and
``supervised_token_share`` (loss-bearing tokens / all non-padding tokens of the batch).

Batch: an optimizer step takes ``per_device_train_batch_size x gradient_accumulation_steps x processes``
conversations, so with those fields it grows with the number of processes; ``global_batch_size`` fixes it
instead (:meth:`SFTRunConfig.accumulation_steps` derives the accumulation from the job's :func:`world_size`).

Phases, in order: config → model + processor → dataset → trainer → train → save (``output_dir/final``).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from trl import SFTConfig, SFTTrainer

from gizmo_gym.config import check_int
# LoraSettings, apply_overrides, latest_checkpoint and set_torch_threads live in trainers.common (shared with
# trainers.grpo); importing them from here keeps working.
from trainers.common import (FullWeightsResume, LoraSettings, apply_overrides, count_parameters, has_accelerator,
                             latest_checkpoint, print_config, run_cli, save_final, set_torch_threads)
from trainers.config import ConfigError, load_config
from trainers.warmup import ScriptedWarmup, scripted_warmup_dataset

__all__ = ["GizmoSFTTrainer", "LoraSettings", "SFTRunConfig", "apply_overrides", "build_trainer", "latest_checkpoint",
           "load_dataset_dir", "main", "set_torch_threads", "train", "world_size"]


def world_size() -> int:
    """Processes of this job: the initialised ``torch.distributed`` group's size, else the launcher's
    ``WORLD_SIZE`` (``accelerate launch``, ``torchrun`` and ``deepspeed`` set it), else 1."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return int(os.environ.get("WORLD_SIZE", "1"))


@dataclass
class SFTRunConfig:
    """Everything ``python -m trainers.sft`` needs. Field docs double as the YAML reference."""

    model: str
    """Hub id (e.g. ``Qwen/Qwen2.5-VL-3B-Instruct``), local checkpoint directory, or ``tiny:DIR``."""
    dataset: str
    """``expert.generate --out`` directory (or a ``datasets.save_to_disk`` one) with ``messages`` and ``images``."""
    output_dir: str
    """Where checkpoints, ``metrics.json`` and ``final/`` (model + processor) go."""
    lora: LoraSettings = field(default_factory=LoraSettings)
    """LoRA or full fine-tuning."""
    learning_rate: float = 2e-5
    """Peak learning rate."""
    lr_scheduler_type: str = "cosine"
    """transformers scheduler name (``cosine``, ``linear``, ``constant_with_warmup``...)."""
    warmup_steps: int = 0
    """Linear warm-up steps."""
    max_steps: int = -1
    """Optimizer steps; -1 trains ``num_train_epochs`` epochs."""
    num_train_epochs: float = 1.0
    """Epochs when ``max_steps`` is -1."""
    per_device_train_batch_size: int = 1
    """Conversations per device per micro-batch."""
    gradient_accumulation_steps: int = 1
    """Micro-batches per optimizer step on each process: a step takes ``per_device_train_batch_size x
    gradient_accumulation_steps x processes`` conversations (leave it at 1 when ``global_batch_size`` is set)."""
    global_batch_size: int | None = None
    """Conversations per optimizer step over all processes, whatever their number: the accumulation becomes
    ``global_batch_size / (per_device_train_batch_size x processes)``, which must be a whole number
    (``None``: ``gradient_accumulation_steps`` as given)."""
    max_length: int | None = None
    """Truncate conversations to this many tokens (``None``: no truncation; keep it above the longest episode,
    since truncation cuts late turns and their images)."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    adam_beta2: float = 0.999
    """AdamW's second-moment decay (0.98 forgets the large early gradients of a random-init model sooner)."""
    max_grad_norm: float = 1.0
    """Gradient clipping norm."""
    logging_steps: int = 10
    """Log every this many optimizer steps."""
    save_steps: int = 500
    """Checkpoint every this many optimizer steps."""
    save_total_limit: int | None = 2
    """Keep at most this many checkpoints."""
    resume: bool = True
    """Resume from the newest ``checkpoint-*`` in ``output_dir`` when there is one."""
    dtype: str = "float32"
    """Weights dtype at load (``float32`` on CPU, ``bfloat16`` on GPUs)."""
    bf16: bool = False
    """bf16 mixed precision (GPU only)."""
    gradient_checkpointing: bool = False
    """Recompute activations in the backward (saves memory on GPUs; off on CPU)."""
    attn_implementation: str | None = None
    """``sdpa``, ``flash_attention_2``... (``None``: transformers' default)."""
    deepspeed: str | None = None
    """Path to a DeepSpeed JSON config (launch with ``accelerate launch`` / ``deepspeed``)."""
    dataloader_num_workers: int = 0
    """Data-loader worker processes."""
    report_to: str = "none"
    """``none``, ``tensorboard``, ``wandb``, ``trackio``."""
    seed: int = 0
    """Seed of initialisation order, shuffling and dropout."""
    torch_threads: int | None = None
    """CPU threads for torch (``None``: torch's default). On a shared, oversubscribed CPU machine 1 thread was
    ~15x faster than 2 (OpenMP threads spin-waiting for each other); see docs/training.md."""
    data_config: str | None = None
    """An ``expert.generate`` YAML (``configs/data/*.yaml``): before training, generate ``dataset`` from it when
    it is missing or incomplete (an interrupted set resumes; a set written with another config is refused)."""
    scripted_warmup: ScriptedWarmup | None = None
    """CPU demo only: when ``dataset`` does not exist, record this scripted warm-up set from the env into it
    (:mod:`trainers.warmup`); real runs point ``dataset`` at ``expert.generate`` output instead."""

    def __post_init__(self):
        check_int("per_device_train_batch_size", self.per_device_train_batch_size, 1)
        check_int("gradient_accumulation_steps", self.gradient_accumulation_steps, 1)
        if self.global_batch_size is not None:
            check_int("global_batch_size", self.global_batch_size, 1)
            if self.gradient_accumulation_steps != 1:
                raise ConfigError(f"global_batch_size {self.global_batch_size} and gradient_accumulation_steps "
                                  f"{self.gradient_accumulation_steps}: set one of them")

    def accumulation_steps(self, world_size: int) -> int:
        """Micro-batches per optimizer step on each of ``world_size`` processes."""
        if self.global_batch_size is None:
            return self.gradient_accumulation_steps
        per_step = self.per_device_train_batch_size * world_size
        if self.global_batch_size % per_step:
            raise ConfigError(f"global_batch_size {self.global_batch_size} is not a multiple of per_device_train_"
                              f"batch_size {self.per_device_train_batch_size} x {world_size} processes")
        return self.global_batch_size // per_step


class GizmoSFTTrainer(FullWeightsResume, SFTTrainer):
    """``SFTTrainer`` that logs the share of loss-bearing tokens per batch and resumes full fine-tuning
    runs with every checkpoint weight (:class:`trainers.common.FullWeightsResume`)."""

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        labels, attention = inputs.get("labels"), inputs.get("attention_mask")
        if labels is not None and attention is not None:
            mode = "train" if self.model.training else "eval"
            share = (labels != -100).sum().item() / max(int(attention.sum().item()), 1)
            self._metrics[mode]["supervised_token_share"].append(share)
        return super().compute_loss(model, inputs, return_outputs=return_outputs,
                                    num_items_in_batch=num_items_in_batch)


def load_dataset_dir(path: str | Path):
    """Load a conversation set and check its columns: ``expert.generate`` output (``DIR/data/shard-*.parquet``,
    read with the expert's own loader) or a ``datasets.save_to_disk`` directory."""
    from datasets import load_from_disk

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"dataset {path} does not exist (write one with `python -m expert.generate --out {path}`)")
    if any((path / "data").glob("shard-*.parquet")):
        from expert.dataset import load_conversations

        ds = load_conversations(path)
    else:
        ds = load_from_disk(str(path))
    missing = {"messages", "images"} - set(ds.column_names)
    if missing:
        raise ConfigError(f"dataset {path} lacks column(s) {sorted(missing)}; has {ds.column_names}")
    return ds


def build_trainer(cfg: SFTRunConfig, train_dataset=None, model=None, processor=None, callbacks=None):
    """Construct the ``SFTTrainer`` for a config.

    Args:
        cfg: the run config.
        train_dataset: overrides ``cfg.dataset`` (a ``datasets.Dataset`` with ``messages`` / ``images``).
        model: an already loaded model (defaults to loading ``cfg.model``).
        processor: an already loaded processor (defaults to loading ``cfg.model``).
        callbacks: extra ``TrainerCallback`` objects.
    """
    from trainers.models import load_model, load_processor

    processor = processor if processor is not None else load_processor(cfg.model)
    processor.tokenizer.padding_side = "right"  # training pads right; generation (policies) pads left
    model = model if model is not None else load_model(cfg.model, cfg.dtype, cfg.attn_implementation)
    dataset = train_dataset if train_dataset is not None else load_dataset_dir(cfg.dataset)
    args = SFTConfig(
        output_dir=cfg.output_dir,
        assistant_only_loss=True,
        max_length=cfg.max_length,
        learning_rate=cfg.learning_rate,
        lr_scheduler_type=cfg.lr_scheduler_type,
        warmup_steps=cfg.warmup_steps,
        max_steps=cfg.max_steps,
        num_train_epochs=cfg.num_train_epochs,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        gradient_accumulation_steps=cfg.accumulation_steps(world_size()),
        weight_decay=cfg.weight_decay,
        adam_beta2=cfg.adam_beta2,
        max_grad_norm=cfg.max_grad_norm,
        logging_steps=cfg.logging_steps,
        save_steps=cfg.save_steps,
        save_total_limit=cfg.save_total_limit,
        bf16=cfg.bf16,
        gradient_checkpointing=cfg.gradient_checkpointing,
        deepspeed=cfg.deepspeed,
        dataloader_num_workers=cfg.dataloader_num_workers,
        report_to=cfg.report_to,
        seed=cfg.seed,
        use_cpu=not has_accelerator(),
    )
    return GizmoSFTTrainer(model=model, args=args, train_dataset=dataset, processing_class=processor,
                           peft_config=cfg.lora.to_peft(), callbacks=callbacks)


def _make_dataset(cfg: SFTRunConfig, train_dataset) -> None:
    """Record the scripted warm-up set, or generate the expert set of ``data_config``, when ``dataset`` is missing."""
    if train_dataset is None and cfg.scripted_warmup is not None and not Path(cfg.dataset).exists():
        print(f"== recording {cfg.scripted_warmup.episodes} scripted warm-up episodes into {cfg.dataset}")
        scripted_warmup_dataset(cfg.scripted_warmup).save_to_disk(cfg.dataset)
    if train_dataset is None and cfg.data_config is not None:
        from expert.data_config import DataConfig
        from expert.generate import generate

        print(f"== expert data: {cfg.data_config} -> {cfg.dataset}")
        generate(load_config(cfg.data_config, DataConfig), cfg.dataset)


def train(cfg: SFTRunConfig, train_dataset=None) -> dict:
    """Run SFT end to end; returns a summary (steps, losses, supervised-token share, trainable parameters, time).

    The model and processor are saved to ``output_dir/final`` and the summary to ``output_dir/metrics.json``.
    """
    from trainers.budget import check_run  # refuses a run whose worst-case episode exceeds max_length / the context
    check_run(cfg, train_dataset=train_dataset)
    from accelerate import PartialState

    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    state = PartialState()  # with several processes only the main one writes files
    with state.main_process_first():  # the main process makes the data; the others then find it complete
        _make_dataset(cfg, train_dataset)
    if train_dataset is None and state.is_main_process:  # what the policy is taught to see (trainers.layout)
        from trainers.layout import write_data_layout

        write_data_layout(cfg, cfg.output_dir)
    trainer = build_trainer(cfg, train_dataset=train_dataset)
    n_train, n_total = count_parameters(trainer.model)
    print(f"== trainers.sft: {cfg.model} | trainable {n_train:,} / {n_total:,} parameters "
          f"({'LoRA' if cfg.lora.enabled else 'full fine-tuning'})")
    print_config(cfg)
    resume = latest_checkpoint(cfg.output_dir) if cfg.resume else None
    if resume:
        print(f"== resuming from {resume}")
    result = trainer.train(resume_from_checkpoint=resume)
    final = save_final(trainer, cfg.output_dir)
    if state.is_main_process and Path(cfg.output_dir, "data_layout.json").is_file():
        shutil.copy(Path(cfg.output_dir, "data_layout.json"), final / "data_layout.json")
    history = trainer.state.log_history
    summary = {
        "global_step": trainer.state.global_step,
        "train_loss": result.training_loss,
        "loss_curve": [h["loss"] for h in history if "loss" in h],
        "supervised_token_share": [h["supervised_token_share"] for h in history if "supervised_token_share" in h],
        "trainable_parameters": n_train,
        "total_parameters": n_total,
        "resumed_from": resume,
        "wall_s": time.perf_counter() - t0,
        "final_dir": str(final),
    }
    if state.is_main_process:
        Path(cfg.output_dir, "metrics.json").write_text(json.dumps(summary, indent=2))
    print(f"== done: {summary['global_step']} steps, loss {summary['loss_curve'][:1]} -> {summary['loss_curve'][-1:]}, "
          f"{summary['wall_s']:.1f} s; model in {final}")
    return summary


def main(argv: list[str] | None = None) -> dict:
    """CLI: ``python -m trainers.sft --config configs/sft/tiny.yaml [--set key=value ...]``."""
    return run_cli(argv, prog="python -m trainers.sft", description="SFT of a VLM policy on GizmoAct expert conversations.",
                   config_cls=SFTRunConfig, train=train)


if __name__ == "__main__":
    main()
