"""GRPO rollout collection: K multi-turn episodes of each task in the env, and dynamic sampling.

:class:`RolloutCollector` keeps a pool of envs (env ``i`` serves rollout slot ``i`` of every batch) and runs
all turns of all rollouts in lock-step batches:

1. the K envs of a group reset from the group's task seed; the task and initial pose of the first are
   handed to the other K - 1 (``options={"task": ...}``), so the group shares them;
2. the first observation becomes the chat prompt (``gizmo_gym.conversation.build_conversation``), its
   tokens are encoded once (:func:`trainers.generation.encode_text`);
3. every turn, ``generate_turn`` (the trainer's sampler) continues each active rollout by one turn, the
   decoded text goes to ``env.step`` verbatim (the env's parser decides validity), and the env's next
   observation is appended as tokens with mask 0 (a turn the per-turn cap cut short is first closed with
   :data:`~trainers.chat.END_OF_TURN`). The training sequence is thus exactly the tokens the sampler saw and
   produced, never a re-tokenisation;
4. a rollout *completes* when its episode ends; it does not complete when its conversation would outgrow
   ``max_completion_length`` first.

:meth:`RolloutCollector.sample_groups` is DAPO's dynamic sampling on top: groups that
:func:`trainers.recipe.filter_groups` rejects (incomplete, or all K rewards on one level) are replaced by
groups of fresh task seeds for up to ``max_rounds`` rounds; groups still missing are filled with rejected ones.

With several processes each one collects its own groups (a group's K rollouts never span processes) and refills
its own rejections from its share of the refill stream. The loops stay in lock-step: given ``any_rank``, every
process runs as many sampling rounds and turns as the busiest one (``generate_turn`` gets an empty list once its
own rollouts are done), so each calls the sampler equally often, as samplers that gather across processes
need (vLLM server mode, DeepSpeed ZeRO-3).

Task seeds come from three streams, all defined here:

- **dataset** tasks: task ``i`` of run seed ``s`` is ``DATASET_SEED_STRIDE * (s + 1) + i`` (7919;
  :func:`dataset_task_seeds`);
- **refills** for rejected groups: the ``j``-th (``j >= 1``) of process ``r`` of ``W`` is
  ``SEED_STRIDE * (s + 1) + (j - 1) * W + r + 1``, i.e. ``SEED_STRIDE * (s + 1) + j`` with one process
  (:func:`refill_seed`, ``gizmo_gym.sharding.SEED_STRIDE = 1_000_003``); the processes interleave, so no two
  draw the same refill;
- **held-out** evaluation tasks: ``HELD_OUT_SEED_BASE + i`` (555 000 up; :func:`held_out_seeds`), the same
  for every run seed.

Within one run they are disjoint while the dataset lies below the held-out seeds,
``7919 * (s + 1) + n_tasks <= 555_000`` (``s = 0``: up to 547 081 tasks; ``s <= 68``: up to 8 589), and there
are at most 445 003 held-out tasks: the refill stream starts above both, at ``1_000_003 * (s + 1) + 1``, and stays
below the next run seed's while a run draws fewer than 1 000 003 refills over all processes.

Example:
    >>> dataset_task_seeds(0, 3), refill_seed(0, 1), held_out_seeds(2)
    ([7919, 7920, 7921], 1000004, [555000, 555001])
    >>> [refill_seed(0, j, rank=r, world_size=2) for j in (1, 2) for r in (0, 1)]
    [1000004, 1000005, 1000006, 1000007]
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from gizmo_gym.conversation import build_conversation, observation_images, user_content
from gizmo_gym.sharding import SEED_STRIDE
from trainers.chat import END_OF_TURN
from trainers.generation import Generation, encode_text
from trainers.recipe import filter_groups

__all__ = ["DATASET_SEED_STRIDE", "HELD_OUT_SEED_BASE", "Rollout", "RolloutCollector", "SampledGroups",
           "dataset_task_seeds", "held_out_seeds", "refill_seed"]

DATASET_SEED_STRIDE = 7919
"""Prime stride between the dataset task-seed streams of run seeds (see the module docstring)."""
HELD_OUT_SEED_BASE = 555_000
"""First seed of the held-out evaluation tasks (fixed seeds, never trained on; see the module docstring)."""


def dataset_task_seeds(seed: int, n: int) -> list[int]:
    """The task seeds of the GRPO prompt dataset of run seed ``seed``: ``7919 * (seed + 1) + i``, ``i < n``."""
    base = DATASET_SEED_STRIDE * (seed + 1)
    return [base + i for i in range(n)]


def refill_seed(seed: int, j: int, rank: int = 0, world_size: int = 1) -> int:
    """The ``j``-th (``j >= 1``) replacement task seed of process ``rank`` of ``world_size`` under run seed
    ``seed``: ``SEED_STRIDE * (seed + 1) + (j - 1) * world_size + rank + 1`` (``SEED_STRIDE * (seed + 1) + j``
    with one process)."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not a process of world_size {world_size}")
    return SEED_STRIDE * (seed + 1) + (j - 1) * world_size + rank + 1


def held_out_seeds(n: int) -> list[int]:
    """The ``n`` held-out task seeds ``HELD_OUT_SEED_BASE + i``."""
    return [HELD_OUT_SEED_BASE + i for i in range(n)]


@dataclass
class Rollout:
    """One multi-turn episode as the token sequence that is trained on."""

    env: object
    """The env it runs in (from the collector's pool)."""
    ids: list
    """Prompt tokens, then every sampled and env token in order."""
    prompt_len: int
    """Tokens of the first prompt (system + first observation + assistant generation prompt)."""
    images: list
    """Every image whose placeholder is in ``ids``, in order."""
    mask: list = field(default_factory=list)
    """Per token after the prompt: 1 sampled (trained), 0 from the env."""
    logps: list = field(default_factory=list)
    """Per token after the prompt: the sampler's log-prob (0.0 on env tokens)."""
    done: bool = False
    """No more turns (the episode ended or the budget ran out)."""
    completed: bool = False
    """The episode ended in the env (stop, an invalid action, the turn limit), not by the token budget."""
    reward: float = 0.0
    """The env's final-step reward (0 when not completed)."""
    turns: int = 0
    """Actions taken."""
    valid: bool = True
    """Every action was valid."""
    stopped: bool = False
    """The episode ended with a valid ``stop``."""


@dataclass
class SampledGroups:
    """One iteration's batch after dynamic sampling."""

    groups: list[list[Rollout]]
    """``n_groups`` groups of K rollouts: the kept ones first, then ``unfilled`` rejected fillers."""
    unfilled: int
    """Groups that no round could fill with a kept group (their advantage must be 0)."""
    sampled: int
    """Groups rolled out in all rounds."""
    rounds: int
    """Sampling rounds run."""
    rejected: dict
    """``{"incomplete": a, "same_level": b}``: rejections over all rounds."""
    all_rewards: list[float]
    """Final rewards of every rollout sampled in any round (kept or rejected)."""


class RolloutCollector:
    """Collects groups of K rollouts per task seed in a pool of envs.

    Args:
        env_factory: zero-argument callable returning a ``GizmoPlacement-v0`` env (e.g. ``make_env(cfg.env)``).
        processor: the policy's processor (chat template + tokenizer + image processor).
        generate_turn: ``rollouts -> [Generation]``, one new turn for each of the given rollouts.
        group_size: K.
        max_new_tokens_per_turn: the per-turn cap (reserved in the budget check before each turn).
        max_completion_length: token budget of a rollout after its first prompt.
        system_prompt: the conversations' system prompt (``None``: the env's ``system_prompt`` option, i.e. the
            conversation of ``env.unwrapped.conversation``).
        seed: the run seed (selects the refill seed stream).
        rank: this process's index, ``world_size``: the number of processes (their share of the refill stream).
        any_rank: ``flag -> bool``, whether the flag is true on any process: a collective each process calls at
            the same points, which keeps the rounds and turns of all processes in lock-step (``None``: one process).
    """

    def __init__(self, env_factory: Callable, processor, generate_turn: Callable[[list[Rollout]], list[Generation]],
                 *, group_size: int, max_new_tokens_per_turn: int, max_completion_length: int,
                 system_prompt: str | None = None, seed: int = 0, rank: int = 0, world_size: int = 1,
                 any_rank: Callable[[bool], bool] | None = None):
        self.env_factory, self.processor, self.generate_turn = env_factory, processor, generate_turn
        self.group_size = group_size
        self.max_new_tokens_per_turn = max_new_tokens_per_turn
        self.max_completion_length = max_completion_length
        self.system_prompt = system_prompt
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.any_rank = any_rank
        self.refills = 0
        """Refill seeds this process drew so far (the next is ``refill_seed(seed, refills + 1, rank, world_size)``)."""
        self._envs: list = []

    def envs(self, n: int) -> list:
        """The first ``n`` envs of the pool (made on first use)."""
        while len(self._envs) < n:
            self._envs.append(self.env_factory())
        return self._envs[:n]

    def next_refill_seed(self) -> int:
        """Draw the next seed of the refill stream."""
        self.refills += 1
        return refill_seed(self.seed, self.refills, self.rank, self.world_size)

    def _any(self, flag: bool) -> bool:
        """Whether ``flag`` holds on any process (on this one alone without ``any_rank``)."""
        return flag if self.any_rank is None else self.any_rank(flag)

    # --------------------------------------------------------------------------------------------- episodes
    def rollout_groups(self, seeds: list[int]) -> list[Rollout]:
        """K rollouts of each task seed (group ``g`` is ``[g * K, (g + 1) * K)``), all turns batched; with
        ``any_rank``, turns go on (with no rollouts here) while any process has an active rollout."""
        K = self.group_size
        rollouts, task = [], None
        for i, env in enumerate(self.envs(len(seeds) * K)):
            if i % K == 0:  # the group's task and initial pose come from its seed ...
                obs, _ = env.reset(seed=int(seeds[i // K]))
                task = env.unwrapped.task
            else:  # ... and are shared by its K rollouts (no regeneration)
                obs, _ = env.reset(seed=int(seeds[i // K]), options={"task": task})
            rollouts.append(self._start(env, obs))
        while self._any(bool(active := [r for r in rollouts if not r.done])):
            for r, gen in zip(active, self.generate_turn(active)):
                self._step(r, gen)
        return rollouts

    def _start(self, env, obs) -> Rollout:
        conv = (env.unwrapped.conversation([obs], []) if self.system_prompt is None
                else build_conversation([obs], [], system_prompt=self.system_prompt))
        text = self.processor.apply_chat_template(conv["messages"], tokenize=False, add_generation_prompt=True)
        ids = list(encode_text(self.processor, text, conv["images"]))
        return Rollout(env=env, ids=ids, prompt_len=len(ids), images=list(conv["images"]))

    def _step(self, r: Rollout, gen: Generation) -> None:
        """Append one sampled turn, send its text to the env, and append the env's answer (or finish)."""
        from PIL import Image

        r.ids += list(gen.token_ids)
        r.mask += [1] * len(gen.token_ids)
        r.logps += list(gen.logprobs)
        r.turns += 1
        obs, reward, terminated, truncated, info = r.env.step(gen.text)
        r.valid = r.valid and bool(info["action"]["valid"])
        if terminated or truncated:
            r.done, r.completed, r.reward = True, True, float(reward)
            r.stopped = info["action"]["name"] == "stop" and bool(info["action"]["valid"])
            return
        imgs = [Image.fromarray(im) for im in observation_images(obs)]
        msg = {"role": "user", "content": user_content(str(obs["prompt"]), len(imgs))}
        suffix = ("" if gen.finished else END_OF_TURN) + "\n" + \
            self.processor.apply_chat_template([msg], tokenize=False, add_generation_prompt=True)
        suffix_ids = encode_text(self.processor, suffix, imgs)
        used = len(r.ids) - r.prompt_len + len(suffix_ids) + self.max_new_tokens_per_turn
        if used > self.max_completion_length:
            r.done, r.completed = True, False  # the conversation outgrew its budget mid-episode
            return
        r.ids += suffix_ids
        r.mask += [0] * len(suffix_ids)
        r.logps += [0.0] * len(suffix_ids)
        r.images += imgs

    # --------------------------------------------------------------------------------------------- batch
    def sample_groups(self, seeds: list[int], max_rounds: int) -> SampledGroups:
        """Dynamic sampling: ``len(seeds)`` groups that :func:`~trainers.recipe.filter_groups` keeps.

        Round 1 rolls out ``seeds``; each later round rolls out one refill seed per group still missing
        (the seeds for the next round are drawn at the end of every round). After ``max_rounds`` rounds the
        missing groups are filled with rejected ones, in rejection order. With ``any_rank`` a process whose batch
        is full takes part in the other processes' later rounds with no groups (``rounds`` counts its own).
        """
        K, n_groups = self.group_size, len(seeds)
        kept, rejected = [], []
        counts = {"incomplete": 0, "same_level": 0}
        sampled = rounds = run = 0
        while run < max_rounds and self._any(len(kept) < n_groups):
            run += 1
            rounds += bool(seeds)
            rollouts = self.rollout_groups(seeds)
            sampled += len(seeds)
            good, why = filter_groups([r.reward for r in rollouts], [r.completed for r in rollouts], K)
            for k, v in why.items():
                counts[k] += v
            for g in range(len(seeds)):
                (kept if g in good else rejected).append(rollouts[g * K:(g + 1) * K])
            seeds = [self.next_refill_seed() for _ in range(n_groups - len(kept))]
        unfilled = max(0, n_groups - len(kept))
        return SampledGroups(groups=kept[:n_groups] + rejected[:unfilled], unfilled=unfilled, sampled=sampled,
                             rounds=rounds, rejected=counts,
                             all_rewards=[r.reward for g in kept + rejected for r in g])
