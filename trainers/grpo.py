"""Multi-turn GRPO in ``GizmoPlacement-v0`` (paper Sec. 2.3.5): ``python -m trainers.grpo --config C``.

One *iteration* collects a batch of ``prompts_per_iteration`` groups — a group is K = ``num_generations``
rollouts (temperature 0.7) of one task from the same initial pose — and optimises it for ``num_iterations``
(two) epochs with TRL's ``GRPOTrainer`` loss:

- **Rollouts** (:class:`trainers.rollouts.RolloutCollector`): every turn the env's observation is turned into a
  user message by ``gizmo_gym.conversation`` (its images reach the next turn and the training forward), the
  policy generates one turn (per-turn token cap, :func:`trainers.generation.generate_turns`), and the text goes
  to ``env.step`` verbatim: the env's own parser decides validity (an invalid action ends the episode with
  reward 0). The training sequence is the exact concatenation of the tokens the sampler saw and produced,
  never a re-tokenisation; env tokens carry mask 0.
- **Reward**: the env's final-step reward (Eq. 7 quantized reward) broadcast to every action token.
- **Dynamic sampling** (:meth:`trainers.rollouts.RolloutCollector.sample_groups` with
  :func:`trainers.recipe.filter_groups`): a group is rejected when any rollout did not complete (its conversation outgrew ``max_completion_length``
  before the episode ended) or when all K rewards are on the same level; fresh tasks are drawn until the batch
  is full (at most ``max_sampling_rounds`` rounds; groups still missing then are filled with rejected groups at
  advantage 0, and ``dynamic_sampling/unfilled_groups`` says so). Rejections are counted and logged.
- **Objective**: ``loss_type="dapo"`` (token-level), ``epsilon`` / ``epsilon_high`` (clip-higher),
  ``delta`` (dual clip), ``scale_rewards="none"`` (:func:`trainers.recipe.group_advantages`, no std
  normalisation), ``beta=0`` (no KL), ``num_iterations=2``.
- **TIS**: with plain ``generate`` the sampler's per-token log-probs are recorded at sampling time and the
  loss of each token is weighted by :func:`trainers.recipe.tis_weights` (``min(π_trainer/π_sampler, C)``);
  with ``use_vllm`` TRL's own ``vllm_importance_sampling_correction`` does it with vLLM's log-probs.

This module is the driver; the config and the trainer are in :mod:`trainers.grpo_trainer`, the rollouts in
:mod:`trainers.rollouts`. Phases of :func:`train`: config → (SFT warm start) → model + processor → env
factory (``gizmo_gym.env_config.make_env``) → trainer → held-out rewards → train → held-out rewards → save
``final/`` and ``metrics.json``. TRL's ``environment_factory`` tool loop is not used: it cannot end a rollout
when the episode ends, routes actions through a tool-call parser (a second grammar) and records no sampler
log-probs without vLLM; the rollout loop is the multi-turn loop of that design, specialised to one XML action
per turn.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

from gizmo_gym.env_config import make_env
from trainers import heldout, sft
from trainers.common import apply_overrides, count_parameters, latest_checkpoint, print_config, run_cli, save_final, \
    set_torch_threads
from trainers.config import ConfigError, load_config
from trainers.grpo_trainer import GizmoGRPOTrainer, GRPORunConfig, RolloutEnvConfig, env_final_reward, grpo_args
from trainers.layout import check_start_layout
from trainers.models import load_model, load_processor
from trainers.rollouts import HELD_OUT_SEED_BASE, dataset_task_seeds, held_out_seeds

__all__ = ["EnvSettings", "GRPORunConfig", "GizmoGRPOTrainer", "HELD_OUT_SEED_BASE", "RolloutEnvConfig",
           "build_trainer", "main", "task_seed_dataset", "train"]

EnvSettings = RolloutEnvConfig
"""Deprecated name of :class:`~trainers.grpo_trainer.RolloutEnvConfig` (``system_prompt`` is now a field of
:class:`GRPORunConfig`)."""


def task_seed_dataset(n: int, seed: int):
    """The prompt dataset GRPOTrainer iterates: one row per task seed (the env owns the task content)."""
    from datasets import Dataset

    seeds = dataset_task_seeds(seed, n)
    return Dataset.from_dict({
        "prompt": [[{"role": "user", "content": f"GizmoPlacement task {s}"}] for s in seeds],
        "task_seed": seeds,
    })


def build_trainer(cfg: GRPORunConfig, model=None, processor=None, env_factory=None, callbacks=None):
    """Construct the :class:`GizmoGRPOTrainer` for a config (model / processor / env factory overridable)."""
    processor = processor if processor is not None else load_processor(cfg.model)
    processor.tokenizer.padding_side = "left"
    model = model if model is not None else load_model(cfg.model, cfg.dtype, cfg.attn_implementation)
    dataset = task_seed_dataset(cfg.prompts_per_iteration * cfg.iterations, cfg.seed)
    env_factory = env_factory if env_factory is not None else functools.partial(make_env, cfg.env)
    return GizmoGRPOTrainer(model=model, reward_funcs=[env_final_reward], args=grpo_args(cfg), train_dataset=dataset,
                            processing_class=processor, peft_config=cfg.lora.to_peft(), callbacks=callbacks,
                            env_factory=env_factory, run=cfg)


def _sft_warm_start(cfg: GRPORunConfig) -> None:
    sft_cfg = apply_overrides(load_config(cfg.init_sft_config, sft.SFTRunConfig), cfg.init_sft_overrides)
    if Path(sft_cfg.output_dir, "final") != Path(cfg.model):
        raise ConfigError(f"init_sft_config writes {sft_cfg.output_dir}/final, but model is {cfg.model}")
    print(f"== {cfg.model} missing: SFT warm start with {cfg.init_sft_config}")
    sft.train(sft_cfg)


def _eval_config(cfg: GRPORunConfig):
    """The held-out evaluation config; its env must show the rollout env's observation layout."""
    from trainers.evaluate import EvalConfig

    ev = load_config(cfg.eval_config, EvalConfig).validate()
    a, b = ev.env.layout(), cfg.env.layout()
    diff = sorted(k for k in a if a[k] != b.get(k))
    if diff:
        raise ConfigError(f"eval_config: {cfg.eval_config}: its env shows another observation layout than the "
                          f"rollout env (" + "; ".join(f"env.{k}: {a[k]!r} vs {b.get(k)!r}" for k in diff) + ")")
    return ev


def _heldout_table(cfg: GRPORunConfig, ev, start: str, final: Path, curve, selection) -> dict:
    """The final held-out table (noop, random, the start and the final policy, each also blind), its plot and
    files."""
    out = Path(cfg.output_dir) / "heldout"
    policies = [("noop", "noop", False), ("random", "random", False), ("start", f"hf:{start}", False),
                ("start, images blanked", f"hf:{start}", True), ("final", f"hf:{final}", False),
                ("final, images blanked", f"hf:{final}", True)]
    rows = []
    for name, policy, blank in policies:
        row = heldout.score(ev, policy, out=out / name.replace(", ", "_").replace(" ", "_"), blank_images=blank)
        rows.append({"name": name, **row})
        print(f"== held-out {name}: reward {row['reward']:.3f} ± {row['reward_sd']:.3f} ({row['n']} tasks)")
    table = {"eval_config": cfg.eval_config, "tasks": ev.tasks, "num": ev.num, "first_task": ev.first_task,
             "start": start, "selection": selection, "rows": rows, "curve": curve.points if curve else []}
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(table, indent=1, default=float))
    md = heldout.table_markdown(rows)
    (out / "table.md").write_text(md + "\n")
    print(md)
    if curve is not None and curve.points:
        by = {r["name"]: r["reward"] for r in rows}
        heldout.plot_curve(curve.points, {k: by[k] for k in ("noop", "random", "final, images blanked")},
                           out / "curve.png", f"{Path(cfg.output_dir).name}: held-out reward ({ev.num} test tasks)")
    return table


def _mean(values: list[float]) -> float:
    return sum(values) / max(len(values), 1)


def train(cfg: GRPORunConfig, model=None, processor=None, env_factory=None) -> dict:
    """Run GRPO end to end; returns the summary written to ``output_dir/metrics.json``."""
    from trainers.budget import check_run  # refuses a run whose worst-case episode exceeds max_completion_length
    check_run(cfg, processor=processor, env_factory=env_factory)
    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    if model is None and cfg.init_sft_config and not Path(cfg.model).exists():
        _sft_warm_start(cfg)
    eval_cfg = _eval_config(cfg) if cfg.eval_config else None
    start, selection = cfg.model, None
    pick = cfg.init_select is not None and model is None
    if pick:
        start, selection = heldout.select_start_once(Path(cfg.model).parent, eval_cfg, cfg.init_select,
                                                     Path(cfg.output_dir) / "init_select.json")
        how = (f"the point of two SFT checkpoints nearest {cfg.init_select.target_reward} after "
               f"{cfg.init_select.bisect_steps} bisection steps" if cfg.init_select.bisect_steps else
               f"the first SFT checkpoint whose validation reward reaches {cfg.init_select.target_reward}, else the best")
        print(f"== GRPO starts from {start} ({how}; validation tasks)")
    if model is None:  # the start this run loads (a model passed in is the caller's)
        check_start_layout(cfg.env, start, cfg.allow_layout_mismatch)
    if pick:
        model, processor = load_model(start, cfg.dtype, cfg.attn_implementation), load_processor(start)
    curve = None
    if eval_cfg is not None and cfg.curve_every > 0:
        proc = processor if processor is not None else load_processor(start)
        curve = heldout.HeldOutCurve(eval_cfg, proc, cfg.num_iterations * cfg.optimizer_steps_per_epoch,
                                     cfg.curve_every, cfg.max_new_tokens_per_turn)
    trainer = build_trainer(cfg, model=model, processor=processor, env_factory=env_factory,
                            callbacks=[curve.callback()] if curve is not None else None)
    n_train, _ = count_parameters(trainer.model)
    print(f"== trainers.grpo: {cfg.model} | trainable {n_train:,} parameters | "
          f"{cfg.prompts_per_iteration} prompts x K={cfg.num_generations} per iteration, {cfg.iterations} iterations")
    print("== TIS: " + ("active, vLLM log-probs through TRL" if cfg.tis and cfg.use_vllm else
                        "active, sampler log-probs recorded by generate" if cfg.tis else "off (tis: false)"))
    print_config(cfg)

    resume = latest_checkpoint(cfg.output_dir) if cfg.resume else None
    held_out = held_out_seeds(cfg.eval_tasks)
    held_before = _mean(trainer.sample_rewards(held_out)) if held_out else None
    trainer.train(resume_from_checkpoint=resume)
    held_after = _mean(trainer.sample_rewards(held_out)) if held_out else None
    trainer.collector.close()  # the rollout worker processes (rollout_workers > 0)
    final = save_final(trainer, cfg.output_dir)

    wall = time.perf_counter() - t0
    summary = {
        "iterations": trainer.iteration_log,
        "log_history": trainer.state.log_history,
        "global_step": trainer.state.global_step,
        "trainable_parameters": n_train,
        "tis": "vllm" if cfg.tis and cfg.use_vllm else "generate" if cfg.tis else "off",
        "wall_s": wall,
        "resumed_from": resume,
        "final_dir": str(final),
        "held_out_reward": {"tasks": len(held_out), "before": held_before, "after": held_after},
    }
    if trainer.accelerator.is_main_process:  # with several processes only the main one scores and writes
        if eval_cfg is not None:
            summary["heldout"] = _heldout_table(cfg, eval_cfg, start, final, curve, selection)
        Path(cfg.output_dir).mkdir(parents=True, exist_ok=True)
        Path(cfg.output_dir, "metrics.json").write_text(json.dumps(summary, indent=2, default=float))
    its = trainer.iteration_log
    if its:
        print(f"== done: {len(its)} iterations in {wall:.1f} s; reward {its[0]['reward_mean']:.3f} -> "
              f"{its[-1]['reward_mean']:.3f} (kept batches); rollout {sum(i['rollout_s'] for i in its) / len(its):.1f} "
              f"s/iteration")
    if held_out:
        print(f"== held-out tasks ({len(held_out)} x K={cfg.num_generations}): mean reward {held_before:.3f} -> "
              f"{held_after:.3f}")
    return summary


def main(argv: list[str] | None = None) -> dict:
    """CLI: ``python -m trainers.grpo --config configs/grpo/tiny.yaml [--set key=value ...]``."""
    return run_cli(argv, prog="python -m trainers.grpo", description="Multi-turn GRPO of a VLM policy in GizmoPlacement-v0.",
                   config_cls=GRPORunConfig, train=train)


if __name__ == "__main__":
    main()
