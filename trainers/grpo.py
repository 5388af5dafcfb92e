"""Multi-turn GRPO in ``GizmoPlacement-v0`` (paper Sec. 2.3.5): ``python -m trainers.grpo --config C``.

One *iteration* collects a batch of ``prompts_per_iteration`` groups — a group is K = ``num_generations``
rollouts (temperature 0.7) of one task from the same initial pose — and optimises it for ``num_iterations``
(two) epochs with TRL's ``GRPOTrainer`` loss:

- **Rollouts** (:meth:`GizmoGRPOTrainer._rollout_groups`): every turn the env's observation is turned into a
  user message by ``gizmo_gym.conversation`` (its images reach the next turn and the training forward), the
  policy generates one turn (per-turn token cap, :func:`trainers.policies.generate_turns`), and the text goes
  to ``env.step`` verbatim: the env's own parser decides validity (an invalid action ends the episode with
  reward 0). The training sequence is the exact concatenation of the tokens the sampler saw and produced,
  never a re-tokenisation; env tokens carry mask 0.
- **Reward**: the env's final-step reward (Eq. 7 quantized reward) broadcast to every action token.
- **Dynamic sampling** (:func:`trainers.recipe.filter_groups`): a group is rejected when any rollout did
  not complete (its conversation outgrew ``max_completion_length`` before the episode ended) or when all K
  rewards are on the same level; fresh tasks are drawn until the batch is full (at most
  ``max_sampling_rounds`` rounds; groups still missing then are filled with rejected groups at advantage 0,
  and ``dynamic_sampling/unfilled_groups`` says so). Rejections are counted and logged.
- **Objective**: ``loss_type="dapo"`` (token-level), ``epsilon`` / ``epsilon_high`` (clip-higher),
  ``delta`` (dual clip), ``scale_rewards="none"`` (:func:`trainers.recipe.group_advantages`, no std
  normalisation), ``beta=0`` (no KL), ``num_iterations=2``.
- **TIS**: with plain ``generate`` the sampler's per-token log-probs are recorded at sampling time and the
  loss of each token is weighted by :func:`trainers.recipe.tis_weights` (``min(π_trainer/π_sampler, C)``);
  with ``use_vllm`` TRL's own ``vllm_importance_sampling_correction`` does it with vLLM's log-probs.

Phases of :func:`train`: config → model + processor → env factory → trainer → train → save ``final/``.
TRL's ``environment_factory`` tool loop is not used: it cannot end a rollout when the episode ends, routes
actions through a tool-call parser (a second grammar) and records no sampler log-probs without vLLM; the
rollout loop here is the multi-turn loop of that design, specialised to one XML action per turn.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from gizmo_gym.sharding import SEED_STRIDE
from trainers.config import ConfigError, load_config, to_dict
from trainers.sft import LoraSettings, apply_overrides, latest_checkpoint, set_torch_threads


@dataclass
class EnvSettings:
    """Keyword arguments of ``gymnasium.make("GizmoPlacement-v0", ...)`` for the RL rollouts."""

    initializer: str | None = "random"
    """Initial-pose distribution (``random``, ``boxer``, ``any6d``, ``sam3d``; paper Table 3 trains with
    the one used at inference)."""
    max_turns: int = 12
    """Turn budget per episode."""
    num_views: int = 1
    """Main views (1-4)."""
    aux_views: int = 0
    """Auxiliary views."""
    ortho: bool = True
    """Orthographic views along the local axes."""
    image_size: int = 448
    """Side of every image in pixels."""
    invalid_action: str = "terminate"
    """``terminate`` (the paper: an invalid action ends the rollout with reward 0) or ``reject``."""
    exclude_symmetric: bool = True
    """Skip symmetric objects (the paper's RL setting)."""
    task_config: str | None = None
    """YAML of a ``TaskGenConfig`` for generated tasks (``None``: the env's default)."""
    tasks: str | None = None
    """A directory of task files instead of generated tasks."""
    system_prompt: str | None = None
    """System prompt of the rollout conversations (``None``: ``gizmo_gym.conversation.SYSTEM_PROMPT``; the
    tiny CPU demo uses a one-line prompt to keep its context short). Must match the SFT data's."""

    def make(self):
        """A fresh env with these settings."""
        import gymnasium as gym

        import gizmo_gym  # noqa: F401  (registers the env id)

        kwargs = dict(initializer=self.initializer, max_turns=self.max_turns, num_views=self.num_views,
                      aux_views=self.aux_views, ortho=self.ortho, image_size=self.image_size,
                      invalid_action=self.invalid_action, exclude_symmetric=self.exclude_symmetric)
        if self.tasks is not None:
            kwargs["tasks"] = self.tasks
        elif self.task_config is not None:
            kwargs["task_config"] = self.task_config
        return gym.make("GizmoPlacement-v0", **kwargs)


@dataclass
class GRPORunConfig:
    """Everything ``python -m trainers.grpo`` needs. Field docs double as the YAML reference."""

    model: str
    """Hub id, local checkpoint (usually the SFT ``final/``), or ``tiny:DIR``."""
    output_dir: str
    """Checkpoints, ``metrics.json`` (per-iteration log) and ``final/``."""
    env: EnvSettings = field(default_factory=EnvSettings)
    """Rollout environment."""
    lora: LoraSettings = field(default_factory=LoraSettings)
    """LoRA or full fine-tuning."""
    iterations: int = 100
    """Collected batches to train on."""
    prompts_per_iteration: int = 40
    """Groups (tasks) per collected batch (paper: >= 40)."""
    num_generations: int = 8
    """K rollouts per task (paper: 8, so >= 320 trajectories per iteration)."""
    temperature: float = 0.7
    """Sampling temperature of the rollouts."""
    top_p: float = 1.0
    """Nucleus sampling threshold (1.0 = off, which keeps the TIS ratio exact)."""
    max_new_tokens_per_turn: int = 160
    """Per-turn token cap (an action is well under 160 tokens)."""
    max_completion_length: int = 16384
    """Token budget of a whole rollout after the first prompt (all turns, env tokens included); a rollout
    that would exceed it did not complete."""
    max_sampling_rounds: int = 8
    """Dynamic sampling gives up refilling after this many rounds per iteration."""
    num_iterations: int = 2
    """Epochs over each collected batch (paper: 2)."""
    optimizer_steps_per_epoch: int = 1
    """Optimizer steps per epoch over the batch (mini-batches)."""
    per_device_train_batch_size: int = 8
    """Rollouts per forward/backward micro-batch."""
    learning_rate: float = 1e-6
    """Learning rate (constant after warm-up by default)."""
    lr_scheduler_type: str = "constant"
    """transformers scheduler name."""
    warmup_steps: int = 0
    """Warm-up optimizer steps."""
    max_grad_norm: float = 1.0
    """Gradient clipping."""
    epsilon: float = 0.2
    """Lower clip range ε_low."""
    epsilon_high: float = 0.28
    """Upper clip range ε_high (clip-higher)."""
    delta: float | None = 3.0
    """Dual-clip cap on the ratio (``None``: off)."""
    tis: bool = True
    """Truncated importance sampling for the sampler/trainer mismatch."""
    tis_clip: float = 2.0
    """TIS truncation C."""
    use_vllm: bool = False
    """Generate with vLLM (GPU); TIS then uses vLLM's log-probs through TRL's options."""
    vllm_mode: str = "colocate"
    """``colocate`` (vLLM in the training processes) or ``server`` (``trl vllm-serve``)."""
    vllm_gpu_memory_utilization: float = 0.35
    """Share of GPU memory for vLLM in colocate mode."""
    dtype: str = "float32"
    """Weights dtype at load."""
    bf16: bool = False
    """bf16 mixed precision (GPU only)."""
    gradient_checkpointing: bool = False
    """Recompute activations (GPU memory saver; off on CPU)."""
    attn_implementation: str | None = None
    """Attention kernel (``sdpa``, ``flash_attention_2``...)."""
    deepspeed: str | None = None
    """DeepSpeed JSON config path."""
    logging_steps: int = 1
    """Log every this many optimizer steps."""
    save_steps: int = 50
    """Checkpoint every this many optimizer steps."""
    save_total_limit: int | None = 2
    """Checkpoints kept."""
    resume: bool = True
    """Resume from the newest checkpoint in ``output_dir``."""
    report_to: str = "none"
    """``none``, ``tensorboard``, ``wandb``, ``trackio``."""
    seed: int = 0
    """Seed of task draws, sampling and initialisation."""
    eval_tasks: int = 0
    """Held-out tasks (fixed seeds, never trained on) rolled out K times with the policy before and after
    training; their mean reward goes to ``metrics.json`` as a controlled learning measurement."""
    torch_threads: int | None = None
    """CPU threads for torch (``None``: torch's default; 1 on a shared CPU machine, see ``SFTRunConfig``)."""
    init_sft_config: str | None = None
    """When ``model`` is a local path that does not exist yet, first run ``trainers.sft`` with this YAML (whose
    ``output_dir``/final must be ``model``); lets the CPU demo run from a fresh clone."""

    def __post_init__(self):
        if self.num_generations < 2:
            raise ConfigError("num_generations must be >= 2 (a group needs a ranking)")
        batch = self.prompts_per_iteration * self.num_generations
        if batch % self.per_device_train_batch_size:
            raise ConfigError(f"prompts_per_iteration * num_generations = {batch} must be a multiple of "
                              f"per_device_train_batch_size = {self.per_device_train_batch_size}")
        micro = batch // self.per_device_train_batch_size
        if micro % self.optimizer_steps_per_epoch:
            raise ConfigError(f"{micro} micro-batches per epoch do not split into {self.optimizer_steps_per_epoch} "
                              f"optimizer steps")

    @property
    def steps_per_generation(self) -> int:
        """Micro-batches in one epoch over a collected batch."""
        return self.prompts_per_iteration * self.num_generations // self.per_device_train_batch_size

    @property
    def max_steps(self) -> int:
        """Optimizer steps of the whole run."""
        return self.iterations * self.num_iterations * self.optimizer_steps_per_epoch


def env_final_reward(completions, env_reward, **kwargs) -> list[float]:
    """The reward function handed to ``GRPOTrainer``: each rollout's final-step env reward (Eq. 7)."""
    return [float(r) for r in env_reward]


@dataclass
class _Rollout:
    env: object
    ids: list
    prompt_len: int
    images: list
    mask: list = field(default_factory=list)
    logps: list = field(default_factory=list)
    done: bool = False
    completed: bool = False
    reward: float = 0.0
    turns: int = 0
    valid: bool = True
    stopped: bool = False


def _trainer_class():
    import torch
    from trl import GRPOTrainer
    from trl.models import unwrap_model_for_generation
    from trl.trainer.utils import pad

    from gizmo_gym.conversation import build_conversation, observation_images, user_content
    from trainers.policies import _image_inputs, encode_text, generate_turns
    from trainers.recipe import filter_groups, group_advantages, tis_weights

    class GizmoGRPOTrainer(GRPOTrainer):
        """``GRPOTrainer`` with multi-turn env rollouts, dynamic sampling and TIS for plain ``generate``.

        Args:
            env_factory: zero-argument callable returning a ``GizmoPlacement-v0`` env.
            run: the :class:`GRPORunConfig` (rollout and recipe settings).
            **kwargs: passed to ``GRPOTrainer``.
        """

        def __init__(self, *args, env_factory, run: GRPORunConfig, **kwargs):
            super().__init__(*args, **kwargs)
            self.env_factory = env_factory
            self.run = run
            self._env_pool: list = []
            self._fresh_seed = 0
            self._tis_local = run.tis and not self.use_vllm
            self.iteration_log: list[dict] = []
            prompt = run.env.system_prompt
            self._conversation_kwargs = {} if prompt is None else {"system_prompt": prompt}

        # ----------------------------------------------------------------- rollouts
        def _envs(self, n: int) -> list:
            while len(self._env_pool) < n:
                self._env_pool.append(self.env_factory())
            return self._env_pool[:n]

        def _next_fresh_seed(self) -> int:
            # Replacement tasks for rejected groups: a seed stream disjoint from the dataset's task seeds.
            self._fresh_seed += 1
            return SEED_STRIDE * (self.run.seed + 1) + self._fresh_seed

        def _generate_turn(self, rollouts: list[_Rollout]):
            cap = self.run.max_new_tokens_per_turn
            if self.use_vllm:
                if self.state.global_step != self._last_loaded_step:
                    self.vllm_generation.sync_weights()
                    self._last_loaded_step = self.state.global_step
                _, ids, logps, _, _ = self.vllm_generation.generate(
                    prompts=[r.ids for r in rollouts], images=[r.images or None for r in rollouts],
                    num_generations=1)
                tok = self.processing_class.tokenizer
                out = []
                for seq, lp in zip(ids, logps):
                    seq = list(seq)[:cap]
                    lp = [x[0] for x in lp][: len(seq)]
                    out.append((seq, lp, tok.decode(seq, skip_special_tokens=True),
                                bool(seq) and seq[-1] in self.eos_token_ids))
                return out
            config = copy.deepcopy(self.generation_config)
            config.max_new_tokens = cap
            with unwrap_model_for_generation(self.model_wrapped, self.accelerator,
                                             gather_deepspeed3_params=self.args.ds3_gather_for_generation,
                                             generation_kwargs=self.generation_kwargs) as model:
                model.eval()
                gens = generate_turns(model, self.processing_class, [r.ids for r in rollouts],
                                      [r.images for r in rollouts], cap, generation_config=config,
                                      image_cache=self._gen_image_cache)
                model.train()
            return [(g.token_ids, g.logprobs, g.text, g.finished) for g in gens]

        def _rollout_groups(self, seeds: list[int]) -> list[_Rollout]:
            """K rollouts of each task seed, all turns batched together across rollouts."""
            K = self.num_generations
            proc = self.processing_class
            envs = self._envs(len(seeds) * K)
            rollouts = []
            task = None
            for i, env in enumerate(envs):
                if i % K == 0:  # the group's task and initial pose come from its seed ...
                    obs, _ = env.reset(seed=int(seeds[i // K]))
                    task = env.unwrapped.task
                else:  # ... and are shared by its K rollouts (no regeneration)
                    obs, _ = env.reset(seed=int(seeds[i // K]), options={"task": task})
                conv = build_conversation([obs], [], **self._conversation_kwargs)
                text = proc.apply_chat_template(conv["messages"], tokenize=False, add_generation_prompt=True)
                ids = encode_text(proc, text, conv["images"])
                rollouts.append(_Rollout(env=env, ids=list(ids), prompt_len=len(ids), images=list(conv["images"])))
            end_of_turn = proc.tokenizer.eos_token  # closes a turn the per-turn cap cut short
            from PIL import Image

            while True:
                active = [r for r in rollouts if not r.done]
                if not active:
                    break
                for r, (new_ids, new_logps, text, finished) in zip(active, self._generate_turn(active)):
                    r.ids += list(new_ids)
                    r.mask += [1] * len(new_ids)
                    r.logps += list(new_logps)
                    r.turns += 1
                    obs, reward, terminated, truncated, info = r.env.step(text)
                    r.valid = r.valid and bool(info["action"]["valid"])
                    if terminated or truncated:
                        r.done, r.completed, r.reward = True, True, float(reward)
                        r.stopped = info["action"]["name"] == "stop" and bool(info["action"]["valid"])
                        continue
                    imgs = [Image.fromarray(im) for im in observation_images(obs)]
                    msg = {"role": "user", "content": user_content(str(obs["prompt"]), len(imgs))}
                    suffix = ("" if finished else end_of_turn) + "\n" + \
                        proc.apply_chat_template([msg], tokenize=False, add_generation_prompt=True)
                    suffix_ids = encode_text(proc, suffix, imgs)
                    used = len(r.ids) - r.prompt_len + len(suffix_ids) + self.run.max_new_tokens_per_turn
                    if used > self.run.max_completion_length:
                        r.done, r.completed = True, False  # the conversation outgrew its budget mid-episode
                        continue
                    r.ids += suffix_ids
                    r.mask += [0] * len(suffix_ids)
                    r.logps += [0.0] * len(suffix_ids)
                    r.images += imgs
            return rollouts

        def sample_rewards(self, seeds: list[int]) -> list[float]:
            """Roll out K episodes of each task seed with the current policy (no training) and return their final
            rewards, grouped by seed: a fixed-task measurement of the policy for monitoring and tests."""
            self._gen_image_cache = {}
            return [r.reward for r in self._rollout_groups(list(seeds))]

        # ----------------------------------------------------------------- batch
        def _generate_and_score_completions(self, inputs):
            device = self.accelerator.device
            mode = "train" if self.model.training else "eval"
            K = self.num_generations
            if len(inputs) % K:
                raise ConfigError(f"a generation batch of {len(inputs)} rows does not split into groups of {K}")
            n_groups = len(inputs) // K
            seeds = [int(inputs[g * K]["task_seed"]) for g in range(n_groups)]
            t0 = time.perf_counter()
            self._gen_image_cache = {}  # pixel rows per image object, shared by generation and the forward
            kept, rejected = [], []
            counts = {"incomplete": 0, "same_level": 0}
            sampled, rounds = 0, 0
            while len(kept) < n_groups and rounds < self.run.max_sampling_rounds:
                rounds += 1
                rollouts = self._rollout_groups(seeds)
                sampled += len(seeds)
                good, why = filter_groups([r.reward for r in rollouts], [r.completed for r in rollouts], K)
                for k, v in why.items():
                    counts[k] += v
                for g in range(len(seeds)):
                    group = rollouts[g * K:(g + 1) * K]
                    (kept if g in good else rejected).append(group)
                missing = n_groups - len(kept)
                seeds = [self._next_fresh_seed() for _ in range(missing)]
            unfilled = max(0, n_groups - len(kept))
            groups = kept[:n_groups] + rejected[:unfilled]
            t_rollout = time.perf_counter() - t0

            flat = [r for g in groups for r in g]
            rewards = torch.tensor(env_final_reward(None, [r.reward for r in flat]), dtype=torch.float32)
            advantages = group_advantages(rewards, K)
            if unfilled:  # filler groups carry no signal by construction
                advantages[(n_groups - unfilled) * K:] = 0.0

            pad_id = self.processing_class.tokenizer.pad_token_id
            prompt_ids = pad([torch.tensor(r.ids[:r.prompt_len]) for r in flat], padding_value=pad_id,
                             padding_side="left").to(device)
            prompt_mask = pad([torch.ones(r.prompt_len, dtype=torch.long) for r in flat], padding_value=0,
                              padding_side="left").to(device)
            completion_ids = pad([torch.tensor(r.ids[r.prompt_len:]) for r in flat], padding_value=pad_id,
                                 padding_side="right").to(device)
            completion_mask = pad([torch.ones(len(r.ids) - r.prompt_len, dtype=torch.long) for r in flat],
                                  padding_value=0, padding_side="right").to(device)
            tool_mask = pad([torch.tensor(r.mask, dtype=torch.long) for r in flat], padding_value=0,
                            padding_side="right").to(device)
            sampler_logps = pad([torch.tensor(r.logps, dtype=torch.float32) for r in flat], padding_value=0.0,
                                padding_side="right").to(device)
            images = [im for r in flat for im in r.images]
            pixel_values, image_grid_thw = _image_inputs(self.processing_class, images, self._gen_image_cache)
            pixel_values, image_grid_thw = pixel_values.to(device), image_grid_thw.to(device)
            num_images = [len(r.images) for r in flat]
            prompt_completion_ids = torch.cat([prompt_ids, completion_ids], dim=1)
            attention_mask = torch.cat([prompt_mask, completion_mask], dim=1)
            mm_token_type_ids = (prompt_completion_ids == self.model.config.image_token_id).long()
            loss_mask = completion_mask * tool_mask

            t1 = time.perf_counter()
            need_old = self._tis_local or (
                self.args.gradient_accumulation_steps % (self.args.steps_per_generation * self.num_iterations) != 0)
            old_logps = None
            if need_old:
                with torch.no_grad():
                    old_logps, _, _ = self._get_per_token_logps_and_entropies(
                        self.model, prompt_completion_ids, attention_mask, completion_ids.size(1),
                        batch_size=self.args.per_device_train_batch_size, num_images=num_images,
                        pixel_values=pixel_values, image_grid_thw=image_grid_thw,
                        mm_token_type_ids=mm_token_type_ids)
            t_old = time.perf_counter() - t1

            # ---- logging
            m = self._metrics[mode]
            m["reward"].append(rewards.mean().item())
            m["reward_std"].append(rewards.std().item())
            m["dynamic_sampling/groups_sampled"].append(float(sampled))
            m["dynamic_sampling/rejected_same_level"].append(float(counts["same_level"]))
            m["dynamic_sampling/rejected_incomplete"].append(float(counts["incomplete"]))
            m["dynamic_sampling/rounds"].append(float(rounds))
            m["dynamic_sampling/unfilled_groups"].append(float(unfilled))
            all_sampled_rewards = [r.reward for g in kept + rejected for r in g]
            m["rollout/reward_all_sampled"].append(sum(all_sampled_rewards) / max(len(all_sampled_rewards), 1))
            m["rollout/turns_mean"].append(sum(r.turns for r in flat) / len(flat))
            m["rollout/valid_rate"].append(sum(r.valid for r in flat) / len(flat))
            m["rollout/stop_rate"].append(sum(r.stopped for r in flat) / len(flat))
            m["rollout/action_tokens"].append(loss_mask.sum().item() / len(flat))
            m["rollout/images_per_rollout"].append(sum(num_images) / len(flat))
            m["time/rollout_s"].append(t_rollout)
            m["time/old_logps_s"].append(t_old)
            if self._tis_local:
                w = tis_weights(old_logps, sampler_logps, loss_mask.to(old_logps.dtype), self.run.tis_clip)
                sel = loss_mask.bool()
                m["tis/weight_mean"].append(w[sel].mean().item() if sel.any() else 1.0)
                m["tis/truncated_frac"].append((w[sel] >= self.run.tis_clip).float().mean().item() if sel.any() else 0.0)
                diff = (old_logps - sampler_logps)[sel]
                m["tis/abs_logp_diff_mean"].append(diff.abs().mean().item() if sel.any() else 0.0)
            self.iteration_log.append({
                "global_step": self.state.global_step,
                "reward_mean": rewards.mean().item(),
                "reward_all_sampled": m["rollout/reward_all_sampled"][-1],
                "groups_sampled": sampled, "rejected": dict(counts), "unfilled_groups": unfilled,
                "rounds": rounds, "turns_mean": m["rollout/turns_mean"][-1],
                "valid_rate": m["rollout/valid_rate"][-1], "rollout_s": t_rollout, "old_logps_s": t_old,
            })

            out = {
                "prompt_ids": prompt_ids, "prompt_mask": prompt_mask,
                "completion_ids": completion_ids, "completion_mask": completion_mask,
                "tool_mask": tool_mask, "advantages": advantages.to(device),
                "num_items_in_batch": loss_mask.sum(),
                "sampling_per_token_logps": sampler_logps,
                "pixel_values": pixel_values, "image_grid_thw": image_grid_thw, "num_images": num_images,
                "mm_token_type_ids": mm_token_type_ids,
            }
            if old_logps is not None:
                out["old_per_token_logps"] = old_logps
            return out

        def _compute_loss(self, model, inputs):
            # TIS with plain generate: a detached non-negative per-token weight multiplies each token's clipped
            # term, which is the same as multiplying its advantage (TRL takes (B, T) advantages).
            if self._tis_local and "old_per_token_logps" in inputs:
                mask = inputs["completion_mask"] * inputs["tool_mask"]
                w = tis_weights(inputs["old_per_token_logps"], inputs["sampling_per_token_logps"],
                                mask.to(inputs["old_per_token_logps"].dtype), self.run.tis_clip)
                adv = inputs["advantages"]
                inputs = {**inputs, "advantages": (adv[:, None] if adv.dim() == 1 else adv) * w}
            return super()._compute_loss(model, inputs)

        def _load_from_checkpoint(self, resume_from_checkpoint, model=None):
            # Trainer's resume loads model.safetensors with a non-strict load_state_dict, but save_pretrained wrote
            # the checkpoint key layout (``visual.*``, ``model.layers.*``): for Qwen2.5-VL only ``lm_head`` matched and
            # a full fine-tuning run silently resumed from its starting weights (transformers#43701). Full weights are
            # loaded through from_pretrained's key mapping instead; adapters (LoRA) and FSDP keep Trainer's path.
            ckpt = Path(resume_from_checkpoint)
            full = (ckpt / "model.safetensors").is_file() or (ckpt / "model.safetensors.index.json").is_file()
            if model is not None or self.is_fsdp_enabled or not full:
                return super()._load_from_checkpoint(resume_from_checkpoint, model)
            loaded = type(self.model).from_pretrained(str(ckpt), dtype=next(self.model.parameters()).dtype)
            self.model.load_state_dict(loaded.state_dict())  # strict: every key must match

    return GizmoGRPOTrainer


HELD_OUT_SEED_BASE = 555_000
"""Seeds of the held-out evaluation tasks (disjoint from the training and refill seed streams)."""


def _mean(values: list[float]) -> float:
    return sum(values) / max(len(values), 1)


def task_seed_dataset(n: int, seed: int):
    """The prompt dataset GRPOTrainer iterates: one row per task seed (the env owns the task content)."""
    from datasets import Dataset

    base = 7919 * (seed + 1)
    return Dataset.from_dict({
        "prompt": [[{"role": "user", "content": f"GizmoPlacement task {base + i}"}] for i in range(n)],
        "task_seed": [base + i for i in range(n)],
    })


def build_trainer(cfg: GRPORunConfig, model=None, processor=None, env_factory=None, callbacks=None):
    """Construct the :class:`GizmoGRPOTrainer` for a config (model / processor / env factory overridable)."""
    import torch
    from trl import GRPOConfig

    from trainers.models import load_model, load_processor

    processor = processor if processor is not None else load_processor(cfg.model)
    processor.tokenizer.padding_side = "left"
    model = model if model is not None else load_model(cfg.model, cfg.dtype, cfg.attn_implementation)
    K = cfg.num_generations
    args = GRPOConfig(
        output_dir=cfg.output_dir,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        steps_per_generation=cfg.steps_per_generation,
        gradient_accumulation_steps=cfg.steps_per_generation // cfg.optimizer_steps_per_epoch,
        num_generations=K,
        num_iterations=cfg.num_iterations,
        max_steps=cfg.max_steps,
        learning_rate=cfg.learning_rate,
        lr_scheduler_type=cfg.lr_scheduler_type,
        warmup_steps=cfg.warmup_steps,
        max_grad_norm=cfg.max_grad_norm,
        temperature=cfg.temperature,
        top_p=cfg.top_p,
        max_completion_length=cfg.max_completion_length,
        loss_type="dapo",
        epsilon=cfg.epsilon,
        epsilon_high=cfg.epsilon_high,
        delta=cfg.delta,
        scale_rewards="none",
        beta=0.0,
        use_vllm=cfg.use_vllm,
        vllm_mode=cfg.vllm_mode,
        vllm_gpu_memory_utilization=cfg.vllm_gpu_memory_utilization,
        vllm_importance_sampling_correction=cfg.tis and cfg.use_vllm,
        vllm_importance_sampling_mode="token_truncate",
        vllm_importance_sampling_clip_max=cfg.tis_clip,
        generation_kwargs={"max_tokens": cfg.max_new_tokens_per_turn} if cfg.use_vllm else None,
        bf16=cfg.bf16,
        gradient_checkpointing=cfg.gradient_checkpointing,
        deepspeed=cfg.deepspeed,
        logging_steps=cfg.logging_steps,
        save_steps=cfg.save_steps,
        save_total_limit=cfg.save_total_limit,
        report_to=cfg.report_to,
        seed=cfg.seed,
        shuffle_dataset=False,
        use_cpu=not torch.cuda.is_available(),
        pad_to_multiple_of=None,
    )
    dataset = task_seed_dataset(cfg.prompts_per_iteration * cfg.iterations, cfg.seed)
    env_factory = env_factory if env_factory is not None else cfg.env.make
    return _trainer_class()(model=model, reward_funcs=[env_final_reward], args=args, train_dataset=dataset,
                            processing_class=processor, peft_config=cfg.lora.to_peft(), callbacks=callbacks,
                            env_factory=env_factory, run=cfg)


def train(cfg: GRPORunConfig, model=None, processor=None, env_factory=None) -> dict:
    """Run GRPO end to end; returns the summary written to ``output_dir/metrics.json``."""
    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    if model is None and cfg.init_sft_config and not Path(cfg.model).exists():
        from trainers import sft

        sft_cfg = load_config(cfg.init_sft_config, sft.SFTRunConfig)
        if Path(sft_cfg.output_dir, "final") != Path(cfg.model):
            raise ConfigError(f"init_sft_config writes {sft_cfg.output_dir}/final, but model is {cfg.model}")
        print(f"== {cfg.model} missing: SFT warm start with {cfg.init_sft_config}")
        sft.train(sft_cfg)
    trainer = build_trainer(cfg, model=model, processor=processor, env_factory=env_factory)
    n_train = sum(p.numel() for p in trainer.model.parameters() if p.requires_grad)
    print(f"== trainers.grpo: {cfg.model} | trainable {n_train:,} parameters | "
          f"{cfg.prompts_per_iteration} prompts x K={cfg.num_generations} per iteration, {cfg.iterations} iterations")
    print("== TIS: " + ("active, vLLM log-probs through TRL" if cfg.tis and cfg.use_vllm else
                        "active, sampler log-probs recorded by generate" if cfg.tis else "off (tis: false)"))
    for k, v in to_dict(cfg).items():
        print(f"   {k:28s} {v}")
    resume = latest_checkpoint(cfg.output_dir) if cfg.resume else None
    held_out = [HELD_OUT_SEED_BASE + i for i in range(cfg.eval_tasks)]
    held_before = _mean(trainer.sample_rewards(held_out)) if held_out else None
    trainer.train(resume_from_checkpoint=resume)
    held_after = _mean(trainer.sample_rewards(held_out)) if held_out else None
    final = Path(cfg.output_dir) / "final"
    trainer.save_model(str(final))
    trainer.processing_class.save_pretrained(str(final))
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
    ap = argparse.ArgumentParser(description="Multi-turn GRPO of a VLM policy in GizmoPlacement-v0.")
    ap.add_argument("--config", required=True, help="YAML file with GRPORunConfig fields")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override top-level fields")
    args = ap.parse_args(argv)
    return train(apply_overrides(load_config(args.config, GRPORunConfig), args.set))


if __name__ == "__main__":
    main()
