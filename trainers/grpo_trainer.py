"""The GRPO run config and the trainer it drives: :class:`GRPORunConfig` and :class:`GizmoGRPOTrainer`.

``GizmoGRPOTrainer`` subclasses TRL's ``GRPOTrainer`` only where the recipe (paper Sec. 2.3.5) needs it:

- ``_generate_and_score_completions``: one collected batch = multi-turn env rollouts with dynamic sampling
  (:class:`trainers.rollouts.RolloutCollector`), group advantages without std normalisation
  (:func:`trainers.recipe.group_advantages`; 0 for filler groups), the batch tensors TRL's loss takes, and
  the per-iteration log;
- ``_compute_loss``: TIS for plain ``generate`` (``min(π_trainer/π_sampler, C)`` per token,
  :func:`trainers.recipe.tis_weights`) on top of TRL's ``dapo`` loss;
- ``_load_from_checkpoint``: full fine-tuning resumes with every weight (:class:`trainers.common.FullWeightsResume`).

The loss itself is TRL's (``loss_type="dapo"``, ``epsilon`` / ``epsilon_high`` clip-higher, ``delta`` dual
clip, ``beta=0``), configured by :func:`grpo_args`. Used by the driver :mod:`trainers.grpo`.

More than one process: ``prompts_per_iteration`` and ``num_generations`` describe the whole job. Each of the W
processes rolls out ``prompts_per_iteration / W`` whole groups (:meth:`GRPORunConfig.rank_batch`): TRL's
``RepeatSampler`` repeats each task K times in a row and the data loader hands process ``r`` the ``r``-th
contiguous slice of ``prompts_per_iteration x K`` rows, so a group never spans processes, its advantage is
computed where it was sampled, and no two processes roll out the same task. Refills come from each process's
share of the refill stream; the logged metrics are reduced over all processes (``iteration_log`` also keeps
each process's own numbers under ``ranks``).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import torch
from accelerate.utils import gather_object
from trl import GRPOConfig, GRPOTrainer
from trl.models import unwrap_model_for_generation
from trl.trainer.utils import pad

from gizmo_gym.env_config import EnvConfig
from trainers.common import FullWeightsResume, LoraSettings, has_accelerator
from gizmo_gym.config import check_int, from_dict
from trainers.config import ConfigError
from trainers.heldout import InitSelection
from trainers.generation import Generation, generate_turns, image_inputs
from trainers.recipe import group_advantages, tis_weights
from trainers.rollouts import Rollout, RolloutCollector, SampledGroups
from trainers.sft import world_size as job_world_size

__all__ = ["GRPORunConfig", "GizmoGRPOTrainer", "RankBatch", "RolloutEnvConfig", "env_final_reward", "grpo_args"]


@dataclass(frozen=True)
class RolloutEnvConfig(EnvConfig):
    """The rollout env: :class:`gizmo_gym.env_config.EnvConfig` (every option is documented there) with the
    paper's RL defaults below."""

    initializer: str | None = "random"
    """Initial-pose distribution; train with the one used at inference (paper Table 3)."""
    exclude_symmetric: bool = True
    """Skip symmetric objects (the paper's RL setting)."""


@dataclass
class GRPORunConfig:
    """Everything ``python -m trainers.grpo`` needs. Field docs double as the YAML reference."""

    model: str
    """Hub id, local checkpoint (usually the SFT ``final/``), or ``tiny:DIR``."""
    output_dir: str
    """Checkpoints, ``metrics.json`` (per-iteration log) and ``final/``."""
    env: RolloutEnvConfig = field(default_factory=RolloutEnvConfig)
    """Rollout environment (``gymnasium.make`` options through ``gizmo_gym.env_config.make_env``)."""
    system_prompt: str | None = None
    """Older spelling of ``env.system_prompt`` (the system prompt of the rollout conversations; ``None``: the
    env's, whose default is ``gizmo_gym.conversation.SYSTEM_PROMPT``). Setting both to different texts is an
    error. Must match the SFT data's."""
    lora: LoraSettings = field(default_factory=LoraSettings)
    """LoRA or full fine-tuning."""
    iterations: int = 100
    """Collected batches to train on."""
    prompts_per_iteration: int = 40
    """Groups (tasks) per collected batch over all processes (paper: >= 40); each of W processes rolls out
    ``prompts_per_iteration / W`` of them, so it must be a multiple of W."""
    num_generations: int = 8
    """K rollouts per task (paper: 8, so >= 320 trajectories per iteration); a group's K rollouts run on one
    process."""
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
    rollout_workers: int = 0
    """Env worker processes per training process (0: the envs run in the training process). With N, each group
    runs in one of N spawned workers (one GL context each), which step its envs and encode its observations
    while this process generates; results are the same for any N (:mod:`trainers.rollouts`)."""
    num_iterations: int = 2
    """Epochs over each collected batch (paper: 2)."""
    optimizer_steps_per_epoch: int = 1
    """Optimizer steps per epoch over the batch (mini-batches)."""
    per_device_train_batch_size: int = 8
    """Rollouts per forward/backward micro-batch on each process."""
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
    """Seed of task draws (the seed streams of :mod:`trainers.rollouts`), sampling and initialisation."""
    eval_tasks: int = 0
    """Held-out tasks (fixed seeds, never trained on) rolled out K times with the policy before and after
    training; their mean reward goes to ``metrics.json`` as a controlled learning measurement."""
    torch_threads: int | None = None
    """CPU threads for torch (``None``: torch's default; 1 on a shared CPU machine, see ``SFTRunConfig``)."""
    init_sft_config: str | None = None
    """When ``model`` is a local path that does not exist yet, first run ``trainers.sft`` with this YAML (whose
    ``output_dir``/final must be ``model``); lets the CPU demo run from a fresh clone."""
    init_sft_overrides: list[str] = field(default_factory=list)
    """``KEY=VALUE`` overrides of ``init_sft_config`` (like ``--set``), e.g. ``[seed=1, output_dir=runs/s1/sft]``
    for another training seed of the whole chain."""
    init_select: InitSelection | None = None
    """Start GRPO from the first SFT checkpoint (``checkpoint-*`` or ``final`` beside ``model``) whose greedy reward
    on validation tasks of ``eval_config``'s family reaches ``target_reward`` (else the best), or with
    ``bisect_steps`` from the point between it and the checkpoint before it nearest the target
    (:class:`trainers.heldout.InitSelection`; the point is written to ``output_dir/start/``); ``None`` starts from
    ``model``. Needs ``eval_config``."""
    eval_config: str | None = None
    """An evaluation YAML (``configs/eval/*.yaml``) naming the held-out test tasks: before and during training the
    greedy held-out reward curve (``curve_every``), after it the table of noop, random, the start, the final
    policy and the final policy with its images blanked, in ``output_dir/heldout/`` (table, plot, reports).
    Its ``env`` must show the same observation layout as ``env`` (``EnvConfig.layout``)."""
    allow_layout_mismatch: bool = False
    """Start even when the start checkpoint's SFT data showed another observation layout than ``env``
    (``trainers.layout``; a warning instead of the error)."""
    curve_every: int = 1
    """Held-out curve point every this many iterations (0: only the final table)."""

    def __post_init__(self):
        if self.system_prompt is not None and self.env.system_prompt not in (None, self.system_prompt):
            raise ConfigError("system_prompt and env.system_prompt differ; set only env.system_prompt")
        self.env.validate()  # a bad env option is a one-line error at load, not at the first reset
        if isinstance(self.init_select, dict):
            self.init_select = from_dict(InitSelection, self.init_select, prefix="init_select.")
        if self.init_select is not None:
            self.init_select.validate()
            if self.eval_config is None:
                raise ConfigError("init_select: needs eval_config (its task family gives the validation tasks)")
        check_int("curve_every", self.curve_every, 0)
        if self.num_generations < 2:
            raise ConfigError("num_generations must be >= 2 (a group needs a ranking)")
        for name in ("prompts_per_iteration", "per_device_train_batch_size", "optimizer_steps_per_epoch"):
            check_int(name, getattr(self, name), 1)
        check_int("rollout_workers", self.rollout_workers, 0)
        self.rank_batch(1)  # more processes only add conditions (checked again by grpo_args)

    def rank_batch(self, world_size: int) -> "RankBatch":
        """What each of ``world_size`` processes does with one collected batch (:class:`RankBatch`).

        Raises:
            ConfigError: the groups, micro-batches or optimizer steps do not divide evenly over the processes.
        """
        P, K, W = self.prompts_per_iteration, self.num_generations, world_size
        if P % W:
            raise ConfigError(f"prompts_per_iteration {P} does not divide over {W} processes (each rolls out whole "
                              f"groups of num_generations {K}): use a multiple of {W}")
        rollouts = P // W * K
        where = f" on each of {W} processes" if W > 1 else ""
        if rollouts % self.per_device_train_batch_size:
            raise ConfigError(f"prompts_per_iteration * num_generations = {rollouts} rollouts{where} must be a "
                              f"multiple of per_device_train_batch_size = {self.per_device_train_batch_size}")
        micro = rollouts // self.per_device_train_batch_size
        if micro % self.optimizer_steps_per_epoch:
            raise ConfigError(f"{micro} micro-batches per epoch{where} do not split into "
                              f"{self.optimizer_steps_per_epoch} optimizer steps")
        return RankBatch(world_size=W, prompts=P // W, rollouts=rollouts, steps_per_generation=micro,
                         gradient_accumulation_steps=micro // self.optimizer_steps_per_epoch,
                         generation_batch_size=P * K)

    @property
    def steps_per_generation(self) -> int:
        """Micro-batches in one epoch over a collected batch on each process of this job
        (:func:`trainers.sft.world_size`)."""
        return self.rank_batch(job_world_size()).steps_per_generation

    @property
    def max_steps(self) -> int:
        """Optimizer steps of the whole run."""
        return self.iterations * self.num_iterations * self.optimizer_steps_per_epoch


@dataclass(frozen=True)
class RankBatch:
    """One collected batch as each process of a job sees it (:meth:`GRPORunConfig.rank_batch`)."""

    world_size: int
    """Processes W."""
    prompts: int
    """Groups this process rolls out: ``prompts_per_iteration / W``."""
    rollouts: int
    """Its rollouts, ``prompts x K``: TRL's per-process generation batch (the ``inputs`` rows)."""
    steps_per_generation: int
    """Its micro-batches of ``per_device_train_batch_size`` in one epoch over the batch."""
    gradient_accumulation_steps: int
    """Micro-batches per optimizer step: ``steps_per_generation / optimizer_steps_per_epoch``."""
    generation_batch_size: int
    """TRL's ``generation_batch_size`` (``per_device_train_batch_size x W x steps_per_generation``): all
    processes' rollouts, ``prompts_per_iteration x K`` for any W."""


def grpo_args(cfg: GRPORunConfig, world_size: int | None = None) -> GRPOConfig:
    """TRL's ``GRPOConfig`` for a run on ``world_size`` processes (``None``: this job's,
    :func:`trainers.sft.world_size`): the recipe's fixed choices plus the config's values, with the batch
    split over the processes by :meth:`GRPORunConfig.rank_batch`."""
    rb = cfg.rank_batch(job_world_size() if world_size is None else world_size)
    return GRPOConfig(
        output_dir=cfg.output_dir,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        steps_per_generation=rb.steps_per_generation,
        gradient_accumulation_steps=rb.gradient_accumulation_steps,
        num_generations=cfg.num_generations,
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
        use_cpu=not has_accelerator(),
        pad_to_multiple_of=None,
    )


def env_final_reward(completions, env_reward, **kwargs) -> list[float]:
    """The reward function handed to ``GRPOTrainer``: each rollout's final-step env reward (Eq. 7)."""
    return [float(r) for r in env_reward]


class GizmoGRPOTrainer(FullWeightsResume, GRPOTrainer):
    """``GRPOTrainer`` with multi-turn env rollouts, dynamic sampling and TIS for plain ``generate``.

    Args:
        env_factory: zero-argument callable returning a ``GizmoPlacement-v0`` env.
        run: the :class:`GRPORunConfig` (rollout and recipe settings).
        **kwargs: passed to ``GRPOTrainer``.
    """

    def __init__(self, *args, env_factory, run: GRPORunConfig, **kwargs):
        super().__init__(*args, **kwargs)
        self.run = run
        acc = self.accelerator
        self.rank_batch = run.rank_batch(acc.num_processes)
        """This process's share of a collected batch."""
        if self.args.generation_batch_size != self.rank_batch.generation_batch_size:
            raise ConfigError(f"TRL's generation batch is {self.args.generation_batch_size} rollouts on "
                              f"{acc.num_processes} processes, but prompts_per_iteration x num_generations = "
                              f"{self.rank_batch.generation_batch_size}: build args with grpo_args(cfg) in this job")
        from transformers.integrations import is_deepspeed_zero3_enabled

        # samplers that gather across processes need a call on every process, also one with no rollouts left
        self._collective_sampler = acc.num_processes > 1 and (
            (self.use_vllm and (self.args.vllm_mode == "server" or self.args.vllm_tensor_parallel_size > 1))
            or (not self.use_vllm and is_deepspeed_zero3_enabled()))
        self.collector = RolloutCollector(
            env_factory, self.processing_class, self._generate_turn, group_size=self.num_generations,
            max_new_tokens_per_turn=run.max_new_tokens_per_turn, max_completion_length=run.max_completion_length,
            system_prompt=run.system_prompt, seed=run.seed, rank=acc.process_index, world_size=acc.num_processes,
            any_rank=self._any_rank if acc.num_processes > 1 else None, workers=run.rollout_workers)
        self._tis_local = run.tis and not self.use_vllm
        self._gen_image_cache: dict = {}  # pixel rows per image object, shared by generation and the forward
        self.iteration_log: list[dict] = []

    # ------------------------------------------------------------------------------------------- sampling
    def _any_rank(self, flag: bool) -> bool:
        """Whether ``flag`` is true on any process (a collective: every process calls it at the same point)."""
        t = torch.tensor([1.0 if flag else 0.0], device=self.accelerator.device)
        return bool(self.accelerator.reduce(t, reduction="sum").item() > 0)

    def _generate_turn(self, rollouts: list[Rollout]) -> list[Generation]:
        """One new turn for each rollout, with the sampler's log-probs (vLLM, or ``generate`` on the model).

        Every process calls it equally often (:class:`~trainers.rollouts.RolloutCollector` keeps them in
        lock-step); with no rollouts it returns ``[]``, after taking part in a sampler that gathers across
        processes (vLLM server mode or tensor parallelism: an empty request; ZeRO-3: a discarded one-token turn).
        """
        cap = self.run.max_new_tokens_per_turn
        if self.use_vllm:
            if self.state.global_step != self._last_loaded_step:
                self.vllm_generation.sync_weights()
                self._last_loaded_step = self.state.global_step
            if not rollouts and not self._collective_sampler:
                return []
            _, ids, logps, _, _ = self.vllm_generation.generate(
                prompts=[r.ids for r in rollouts], images=[r.images or None for r in rollouts], num_generations=1)
            tok = self.processing_class.tokenizer
            out = []
            for seq, lp in zip(ids, logps):
                seq = list(seq)[:cap]
                lp = [x[0] for x in lp][: len(seq)]
                out.append(Generation(seq, lp, tok.decode(seq, skip_special_tokens=True),
                                      bool(seq) and seq[-1] in self.eos_token_ids))
            return out
        if not rollouts and not self._collective_sampler:
            return []
        contexts, images = [r.ids for r in rollouts], [r.images for r in rollouts]
        if not rollouts:  # ZeRO-3: generate (synced across processes) on a placeholder, then drop it
            contexts, images, cap = [[self.processing_class.tokenizer.pad_token_id]], [[]], 1
        config = copy.deepcopy(self.generation_config)
        config.max_new_tokens = cap
        with unwrap_model_for_generation(self.model_wrapped, self.accelerator,
                                         gather_deepspeed3_params=self.args.ds3_gather_for_generation,
                                         generation_kwargs=self.generation_kwargs) as model:
            model.eval()
            gens = generate_turns(model, self.processing_class, contexts, images, cap, generation_config=config,
                                  image_cache=self._gen_image_cache)
            model.train()
        return gens if rollouts else []

    def sample_rewards(self, seeds: list[int]) -> list[float]:
        """Roll out K episodes of each task seed with the current policy (no training) and return their final
        rewards as one flat list, the K rewards of each seed consecutive: a fixed-task measurement of the policy
        for monitoring and tests. With W processes (all must call it), process r rolls out seeds ``r, r + W, ...``
        and every process returns the whole list."""
        self._gen_image_cache = {}
        W, K = self.accelerator.num_processes, self.num_generations
        mine = [r.reward for r in self.collector.rollout_groups(list(seeds)[self.accelerator.process_index::W])]
        if W == 1:
            return mine
        parts = gather_object([mine])
        return [x for i in range(len(seeds)) for x in parts[i % W][i // W * K:(i // W + 1) * K]]

    # ------------------------------------------------------------------------------------------- batch
    def _generate_and_score_completions(self, inputs):
        mode = "train" if self.model.training else "eval"  # read before the rollouts switch the model's mode
        K = self.num_generations
        if mode == "train" and len(inputs) != self.rank_batch.rollouts:
            raise ConfigError(f"this process got {len(inputs)} rows, not its {self.rank_batch.prompts} groups x K={K}")
        if len(inputs) % K:
            raise ConfigError(f"a generation batch of {len(inputs)} rows does not split into groups of {K}")
        seeds = [int(inputs[g * K]["task_seed"]) for g in range(len(inputs) // K)]
        if any(int(row["task_seed"]) != seeds[i // K] for i, row in enumerate(inputs)):
            raise ConfigError(f"the rows of a group of {K} hold different tasks: "
                              f"{[int(row['task_seed']) for row in inputs]}")
        t0 = time.perf_counter()
        self._gen_image_cache = {}
        sampled = self.collector.sample_groups(seeds, self.run.max_sampling_rounds)
        t_rollout = time.perf_counter() - t0
        batch = self._batch_tensors(sampled)
        t1 = time.perf_counter()
        old_logps = self._old_logps(batch)
        t_old = time.perf_counter() - t1
        if old_logps is not None:
            batch["old_per_token_logps"] = old_logps
        self._log_iteration(mode, seeds, sampled, batch, t_rollout, t_old)
        return batch

    def _batch_tensors(self, sampled: SampledGroups) -> dict:
        """The groups as the batch TRL's loss takes: left-padded prompts, right-padded completions (env tokens
        have ``tool_mask`` 0), sampler log-probs, image tensors and advantages (0 for filler groups).

        A row is a training sample (:meth:`~trainers.rollouts.Rollout.samples`): a whole rollout, or under an image
        window (``env.image_history``) one turn of it, every turn carrying its rollout's advantage. TRL cuts the
        rows into ``steps_per_generation`` equal micro-batches, so windowed rows are padded to a multiple of it
        with copies of the last row whose ``tool_mask`` is 0 (no loss, no token count)."""
        device = self.accelerator.device
        flat = [r for g in sampled.groups for r in g]
        rewards = torch.tensor(env_final_reward(None, [r.reward for r in flat]), dtype=torch.float32)
        per_rollout = group_advantages(rewards, self.num_generations)
        if sampled.unfilled:  # filler groups carry no signal by construction
            per_rollout[len(flat) - sampled.unfilled * self.num_generations:] = 0.0
        rows = [smp for r in flat for smp in r.samples()]
        advantages = torch.cat([per_rollout[i].repeat(len(r.samples())) for i, r in enumerate(flat)])
        n_pad = -len(rows) % self.args.steps_per_generation
        trained = [1] * len(rows) + [0] * n_pad
        rows += [rows[-1]] * n_pad
        advantages = torch.cat([advantages, torch.zeros(n_pad)])

        def padded(rows, value, side):
            return pad(rows, padding_value=value, padding_side=side).to(device)

        pad_id = self.processing_class.tokenizer.pad_token_id
        completion_ids = padded([torch.tensor(r.ids[r.prompt_len:]) for r in rows], pad_id, "right")
        prompt_ids = padded([torch.tensor(r.ids[:r.prompt_len]) for r in rows], pad_id, "left")
        pixel_values, image_grid_thw = image_inputs(self.processing_class, [im for r in rows for im in r.images],
                                                    self._gen_image_cache)
        tool_mask = padded([torch.tensor(r.mask, dtype=torch.long) * t for r, t in zip(rows, trained)], 0, "right")
        completion_mask = padded([torch.ones(len(r.ids) - r.prompt_len, dtype=torch.long) for r in rows], 0, "right")
        return {
            "prompt_ids": prompt_ids,
            "prompt_mask": padded([torch.ones(r.prompt_len, dtype=torch.long) for r in rows], 0, "left"),
            "completion_ids": completion_ids,
            "completion_mask": completion_mask,
            "tool_mask": tool_mask,
            "advantages": advantages.to(device),
            # all processes' action tokens: TRL's dapo loss divides by it / num_processes, DDP averages
            "num_items_in_batch": self.accelerator.gather((completion_mask * tool_mask).sum()).sum(),
            "sampling_per_token_logps": padded([torch.tensor(r.logps, dtype=torch.float32) for r in rows], 0.0,
                                               "right"),
            "pixel_values": pixel_values.to(device),
            "image_grid_thw": image_grid_thw.to(device),
            "num_images": [len(r.images) for r in rows],
            "mm_token_type_ids": (torch.cat([prompt_ids, completion_ids], dim=1)
                                  == self.model.config.image_token_id).long(),
        }

    def _old_logps(self, batch: dict):
        """Log-probs of the collecting policy, recomputed by the trainer's forward, when TIS or TRL's several
        optimizer steps per batch need them (else ``None``: TRL then uses the detached current ones)."""
        several_steps = self.args.gradient_accumulation_steps % (self.args.steps_per_generation * self.num_iterations)
        if not (self._tis_local or several_steps != 0):
            return None
        with torch.no_grad():
            logps, _, _ = self._get_per_token_logps_and_entropies(
                self.model, torch.cat([batch["prompt_ids"], batch["completion_ids"]], dim=1),
                torch.cat([batch["prompt_mask"], batch["completion_mask"]], dim=1), batch["completion_ids"].size(1),
                batch_size=self.args.per_device_train_batch_size, num_images=batch["num_images"],
                pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"],
                mm_token_type_ids=batch["mm_token_type_ids"])
        return logps

    def _log_iteration(self, mode: str, seeds: list[int], sampled: SampledGroups, batch: dict, t_rollout: float,
                       t_old: float):
        """TRL metrics (``dynamic_sampling/*``, ``rollout/*``, ``tis/*``, ``time/*``) and one ``iteration_log`` row,
        both over all processes and the same on each: counts (groups sampled, rejections, unfilled groups) are
        summed, means and ``reward_std`` are over all their rollouts (``tis/*``: action tokens), ``rounds`` and
        ``time/*`` are the largest process's. The row's ``ranks`` keeps each process's own numbers."""
        flat = [r for g in sampled.groups for r in g]
        loss_mask = batch["completion_mask"] * batch["tool_mask"]
        local = {"rank": self.accelerator.process_index, "seeds": list(seeds), "rewards": [r.reward for r in flat],
                 "all_rewards": list(sampled.all_rewards), "turns": [r.turns for r in flat],
                 "valid": [bool(r.valid) for r in flat], "stopped": [bool(r.stopped) for r in flat],
                 "action_tokens": [sum(sum(smp.mask) for smp in r.samples()) for r in flat],
                 "images": [sum(len(smp.images) for smp in r.samples()) for r in flat],
                 "groups_sampled": sampled.sampled, "rejected": dict(sampled.rejected), "rounds": sampled.rounds,
                 "unfilled_groups": sampled.unfilled, "rollout_s": t_rollout, "old_logps_s": t_old,
                 "generate_s": sampled.generate_s, "env_s": sampled.env_s}
        if self._tis_local:
            old, sampler = batch["old_per_token_logps"], batch["sampling_per_token_logps"]
            w = tis_weights(old, sampler, loss_mask.to(old.dtype), self.run.tis_clip)
            sel = loss_mask.bool()
            local["tis"] = [int(sel.sum()), w[sel].sum().item(), int((w[sel] >= self.run.tis_clip).sum()),
                            (old - sampler)[sel].abs().sum().item()]
        ranks = gather_object([local])

        def every(key):
            return [v for part in ranks for v in part[key]]

        def total(key):
            return sum(part[key] for part in ranks)

        rewards, all_rewards = torch.tensor(every("rewards"), dtype=torch.float32), every("all_rewards")
        n = len(rewards)
        rejected = {k: sum(part["rejected"][k] for part in ranks) for k in local["rejected"]}
        row = {
            "global_step": self.state.global_step,
            "reward_mean": rewards.mean().item(),
            "reward_all_sampled": sum(all_rewards) / max(len(all_rewards), 1),
            "groups_sampled": total("groups_sampled"), "rejected": rejected,
            "unfilled_groups": total("unfilled_groups"), "rounds": max(part["rounds"] for part in ranks),
            "turns_mean": sum(every("turns")) / n, "valid_rate": sum(every("valid")) / n,
            "rollout_s": max(part["rollout_s"] for part in ranks),
            "generate_s": max(part["generate_s"] for part in ranks),
            "env_s": max(part["env_s"] for part in ranks),
            "old_logps_s": max(part["old_logps_s"] for part in ranks),
            "ranks": [{"rank": part["rank"], "seeds": part["seeds"], "rollouts": len(part["rewards"]),
                       "groups_sampled": part["groups_sampled"], "rounds": part["rounds"],
                       "turns_mean": sum(part["turns"]) / max(len(part["turns"]), 1), "rollout_s": part["rollout_s"]}
                      for part in ranks],
        }
        m = self._metrics[mode]
        m["reward"].append(row["reward_mean"])
        m["reward_std"].append(rewards.std().item())
        m["dynamic_sampling/groups_sampled"].append(float(row["groups_sampled"]))
        m["dynamic_sampling/rejected_same_level"].append(float(rejected["same_level"]))
        m["dynamic_sampling/rejected_incomplete"].append(float(rejected["incomplete"]))
        m["dynamic_sampling/rounds"].append(float(row["rounds"]))
        m["dynamic_sampling/unfilled_groups"].append(float(row["unfilled_groups"]))
        m["rollout/reward_all_sampled"].append(row["reward_all_sampled"])
        m["rollout/turns_mean"].append(row["turns_mean"])
        m["rollout/valid_rate"].append(row["valid_rate"])
        m["rollout/stop_rate"].append(sum(every("stopped")) / n)
        m["rollout/action_tokens"].append(sum(every("action_tokens")) / n)
        m["rollout/images_per_rollout"].append(sum(every("images")) / n)
        m["time/rollout_s"].append(row["rollout_s"])
        m["time/generate_s"].append(row["generate_s"])
        m["time/env_s"].append(row["env_s"])
        m["time/old_logps_s"].append(row["old_logps_s"])
        if self._tis_local:
            tokens, w_sum, truncated, diff = (sum(part["tis"][i] for part in ranks) for i in range(4))
            m["tis/weight_mean"].append(w_sum / tokens if tokens else 1.0)
            m["tis/truncated_frac"].append(truncated / tokens if tokens else 0.0)
            m["tis/abs_logp_diff_mean"].append(diff / tokens if tokens else 0.0)
        self.iteration_log.append(row)

    # ------------------------------------------------------------------------------------------- loss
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
