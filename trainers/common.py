"""What ``trainers.sft`` and ``trainers.grpo`` share: LoRA settings, ``--set`` overrides, checkpoints and
resume, the hyperparameter table, CPU threads and saving ``final/``.

Imports ``torch`` / ``transformers`` / ``peft`` only inside the functions that need them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from gizmo_gym.config import ConfigError, from_dict, load_config, to_dict

__all__ = ["DEFAULT_LORA_TARGETS", "FullWeightsResume", "LoraSettings", "apply_overrides", "count_parameters",
           "has_accelerator", "latest_checkpoint", "print_config", "save_final", "set_torch_threads"]

DEFAULT_LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
"""The language model's linear layers (Qwen2.5-VL names)."""


@dataclass
class LoraSettings:
    """PEFT LoRA settings; ``enabled: false`` means full fine-tuning."""

    enabled: bool = False
    """Train a LoRA adapter instead of all weights."""
    r: int = 16
    """LoRA rank."""
    alpha: int = 32
    """LoRA scaling alpha."""
    dropout: float = 0.05
    """Dropout on the LoRA path."""
    target_modules: list[str] = field(default_factory=lambda: list(DEFAULT_LORA_TARGETS))
    """Module names (suffixes) that get adapters; the defaults cover the language model's linear layers."""

    def to_peft(self):
        """The ``peft.LoraConfig`` (or ``None`` when disabled)."""
        if not self.enabled:
            return None
        from peft import LoraConfig

        return LoraConfig(r=self.r, lora_alpha=self.alpha, lora_dropout=self.dropout,
                          target_modules=list(self.target_modules), task_type="CAUSAL_LM")


def apply_overrides(cfg, pairs: list[str]):
    """Return ``cfg`` with ``KEY=VALUE`` overrides applied (values parsed as YAML, checked like the file).

    Example:
        >>> lora = apply_overrides(LoraSettings(), ["enabled=true", "target_modules=[q_proj]"])
        >>> lora.enabled, lora.target_modules, lora.r
        (True, ['q_proj'], 16)

    Raises:
        ConfigError: a pair without ``=``, an unknown key or a value of the wrong type.
    """
    import yaml

    if not pairs:
        return cfg
    data = to_dict(cfg)
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"override {pair!r} is not KEY=VALUE")
        key, value = pair.split("=", 1)
        data[key] = yaml.safe_load(value)
    return from_dict(type(cfg), data)


def set_torch_threads(n: int | None) -> None:
    """``torch.set_num_threads(n)`` when ``n`` is given (CPU runs)."""
    if n is not None:
        import torch

        if n < 1:
            raise ConfigError(f"torch_threads must be >= 1, got {n}")
        torch.set_num_threads(n)


def has_accelerator() -> bool:
    """Whether a CUDA device is visible (otherwise the trainers run with ``use_cpu=True``)."""
    import torch

    return torch.cuda.is_available()


def latest_checkpoint(output_dir: str | Path) -> str | None:
    """The newest ``checkpoint-N`` directory in ``output_dir``, or ``None``."""
    from transformers.trainer_utils import get_last_checkpoint

    out = Path(output_dir)
    return get_last_checkpoint(str(out)) if out.is_dir() else None


def count_parameters(model) -> tuple[int, int]:
    """``(trainable, total)`` parameter counts."""
    params = list(model.parameters())
    return sum(p.numel() for p in params if p.requires_grad), sum(p.numel() for p in params)


def print_config(cfg) -> None:
    """Print a run config as a two-column table of its top-level fields."""
    for k, v in to_dict(cfg).items():
        print(f"   {k:28s} {v}")


def save_final(trainer, output_dir: str | Path) -> Path:
    """Save the trained model (the adapter under LoRA) and its processor to ``output_dir/final``; return it."""
    final = Path(output_dir) / "final"
    trainer.save_model(str(final))
    trainer.processing_class.save_pretrained(str(final))
    return final


class FullWeightsResume:
    """Mixin for a ``transformers.Trainer`` subclass: resuming a full fine-tuning run restores every weight.

    Trainer's resume loads ``model.safetensors`` with a non-strict ``load_state_dict``, but ``save_pretrained``
    wrote the checkpoint key layout (``visual.*``, ``model.layers.*``): for Qwen2.5-VL only ``lm_head`` matched,
    and a full fine-tuning run silently resumed from its starting weights (transformers#43701). Full weights are
    loaded through ``from_pretrained``'s key mapping instead, then strictly; adapters (LoRA) and FSDP keep
    Trainer's own path. List it before the Trainer class: ``class T(FullWeightsResume, SFTTrainer)``.
    """

    def _load_from_checkpoint(self, resume_from_checkpoint, model=None):
        ckpt = Path(resume_from_checkpoint)
        full = (ckpt / "model.safetensors").is_file() or (ckpt / "model.safetensors.index.json").is_file()
        if model is not None or self.is_fsdp_enabled or not full:
            return super()._load_from_checkpoint(resume_from_checkpoint, model)
        loaded = type(self.model).from_pretrained(str(ckpt), dtype=next(self.model.parameters()).dtype)
        self.model.load_state_dict(loaded.state_dict())  # strict: every key must match


def run_cli(argv: list[str] | None, *, prog: str, description: str, config_cls, train):
    """The command line of a trainer: ``--config YAML [--set key=value ...] [--plan]``, then ``train(config)``.

    ``--plan`` prints the context budget of the run's worst-case episode (:func:`trainers.budget.plan_text`:
    tokens and images per turn, the totals against the limits, an activation-memory estimate) and returns
    without training or loading weights. A user error (a bad config, override or value: :class:`ConfigError`)
    is one line on stderr and exit 2, not a traceback.
    """
    import argparse

    ap = argparse.ArgumentParser(prog=prog, description=description,  # a one-line usage above each error
                                 usage=f"{prog} [-h] --config CONFIG [--set KEY=VALUE ...] [--plan]")
    ap.add_argument("--config", required=True, help=f"YAML file with {config_cls.__name__} fields")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override top-level fields, YAML-typed (e.g. --set max_steps=10 output_dir=/tmp/x)")
    ap.add_argument("--plan", action="store_true",
                    help="print the worst-case episode's tokens per turn against the limits, then exit (no training)")
    args = ap.parse_args(argv)
    try:
        cfg = apply_overrides(load_config(args.config, config_cls), args.set)
        if args.plan:
            from trainers.budget import plan_text

            print(plan_text(cfg))
            return None
        return train(cfg)
    except ConfigError as e:
        ap.error(str(e))
