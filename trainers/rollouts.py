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

Under an image window (the env's ``image_history: N``) the history is re-written every turn (older images give
way to a text marker), so a rollout is not one sequence: every turn the env host builds the next prompt from the
whole windowed conversation (:func:`history_prompt`), the sampled turn is closed as a :class:`TurnSample` (the
exact prompt the sampler continued, then its tokens) and :meth:`Rollout.samples` gives the turns as the training
samples; the budget then bounds the newest prompt after the first one.

Where the envs run: with ``workers=0`` in this process; with ``workers=N`` in N spawned worker processes (one GL
context each), group ``g`` in worker ``g % N`` for all its turns. Either way one :class:`EnvHost` per process
holds the envs, resets them, steps them and turns each observation into the tokens and images the rollout
appends (chat template and :func:`~trainers.generation.encode_text`), so the workers also take that CPU work off
the training process. Generation stays in this process. A worker's results are appended as soon as that worker
answers, while the others still step. The K envs of a group hold one renderer
(``GizmoPlacementEnv.share_renderer``): the task's static render data are built once per group, not K times.
Results do not depend on ``workers``: an episode is a function of its seed, its task and the texts sent to it.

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

import functools
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

from gizmo_gym.config import check_int
from gizmo_gym.conversation import build_conversation, observation_images, user_content
from gizmo_gym.sharding import SEED_STRIDE
from gizmo_gym.workers import WorkerDied
from trainers.chat import END_OF_TURN
from trainers.generation import Generation, encode_text
from trainers.recipe import filter_groups

__all__ = ["DATASET_SEED_STRIDE", "HELD_OUT_SEED_BASE", "EnvHost", "EnvOutcome", "Rollout", "RolloutCollector",
           "SampledGroups", "TurnSample", "dataset_task_seeds", "history_prompt", "held_out_seeds", "refill_seed"]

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
    """The env it runs in (from the collector's pool); ``None`` when it runs in a worker process."""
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
    first_prompt_len: int = 0
    """Tokens of the first prompt (the token budget counts what follows it)."""
    turn_samples: list = field(default_factory=list)
    """With an image window (``env.image_history``): the closed turns, each a :class:`TurnSample` of the context
    the sampler saw at that turn and the tokens it produced; ``ids`` / ``images`` are then the open turn's."""

    def samples(self) -> list:
        """The training samples of this rollout: itself (one sequence: full history), or its turns (a window)."""
        return self.turn_samples if self.turn_samples else [self]


@dataclass
class TurnSample:
    """One turn of a rollout under an image window: the exact context the sampler was given and its tokens."""

    ids: list
    """The turn's prompt (the windowed conversation so far, as given to the sampler), then the sampled tokens."""
    prompt_len: int
    """Tokens of the prompt."""
    images: list
    """The prompt's images, in placeholder order."""
    mask: list
    """Per token after the prompt: 1 (every token of a turn sample is sampled)."""
    logps: list
    """Per token after the prompt: the sampler's log-prob."""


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
    generate_s: float = 0.0
    """Seconds in ``generate_turn`` over all rounds."""
    env_s: float = 0.0
    """Seconds this process spent on the envs over all rounds: resets, steps and observation encoding, in
    this process or waiting for the workers."""


@dataclass
class EnvOutcome:
    """What one env step gives the rollout (:meth:`EnvHost.step`)."""

    done: bool
    """The episode ended (terminated or truncated)."""
    reward: float
    """The env's reward of the step (the final reward when ``done``)."""
    valid: bool
    """The action was valid."""
    stopped: bool
    """The episode ended with a valid ``stop``."""
    ids: list | None = None
    """Unless ``done``: the next observation's tokens (closing the turn with ``END_OF_TURN`` if the cap cut it,
    the user message, the assistant generation prompt)."""
    images: list | None = None
    """Unless ``done``: its images (PIL), in placeholder order."""
    restart: bool = False
    """``ids`` / ``images`` are the whole next prompt (an image window re-writes the history each turn), not a
    suffix to append."""


def first_prompt(env, obs, processor, system_prompt: str | None) -> tuple[list[int], list]:
    """``(ids, images)`` of a rollout's first prompt: the conversation of the first observation (``system_prompt``,
    or the env's own conversation when ``None``) through the chat template, ending with the generation prompt."""
    return history_prompt(env, [obs], [], processor, system_prompt)


def history_prompt(env, observations: list, actions: list[str], processor,
                   system_prompt: str | None) -> tuple[list[int], list]:
    """``(ids, images)`` of the prompt for the next action after ``observations`` and the ``actions`` taken: the
    env's conversation (its ``image_history`` window applied; ``system_prompt`` replacing the env's when given)
    through the chat template, ending with the generation prompt."""
    u = env.unwrapped
    conv = (u.conversation(observations, actions) if system_prompt is None else
            build_conversation(observations, actions, system_prompt=system_prompt,
                               max_image_turns=getattr(u, "image_history", None)))
    text = processor.apply_chat_template(conv["messages"], tokenize=False, add_generation_prompt=True)
    return list(encode_text(processor, text, conv["images"])), list(conv["images"])


class EnvHost:
    """The envs of one process (the training process or a worker): rollout slot ``i`` of every call is env ``i``.

    Args:
        env_factory: zero-argument callable returning a ``GizmoPlacement-v0`` env.
        processor: the policy's processor (the observations' tokens are made here).
        group_size: K; slots ``[g * K, (g + 1) * K)`` are group ``g``.
        system_prompt: as :class:`RolloutCollector`'s.
    """

    def __init__(self, env_factory: Callable, processor, group_size: int, system_prompt: str | None = None):
        self.env_factory, self.processor = env_factory, processor
        self.group_size, self.system_prompt = group_size, system_prompt
        self.envs: list = []
        self.history: dict = {}
        """Per slot, under an image window: ``(observations, action texts)`` of its episode so far."""
        self.busy_s = 0.0
        """Seconds spent in :meth:`start` and :meth:`step` so far."""

    def pool(self, n: int) -> list:
        """The first ``n`` envs (made on first use)."""
        while len(self.envs) < n:
            self.envs.append(self.env_factory())
        return self.envs[:n]

    def start(self, seeds: list[int]) -> list[tuple[list[int], list]]:
        """Reset K envs per task seed and return each rollout's first prompt (:func:`first_prompt`).

        The first env of a group resets from the seed; the other K - 1 take its task and initial pose
        (``options={"task": ...}``) and draw with its renderer (``share_renderer``, where the env has it)."""
        t0, K, out = time.perf_counter(), self.group_size, []
        for i, env in enumerate(self.pool(len(seeds) * K)):
            if i % K == 0:  # the group's task and initial pose come from its seed ...
                lead = env.unwrapped
                obs, _ = env.reset(seed=int(seeds[i // K]))
            else:  # ... and are shared by its K rollouts (no regeneration), with one renderer
                share = getattr(env.unwrapped, "share_renderer", None)
                if share is not None:
                    share(lead)
                obs, _ = env.reset(seed=int(seeds[i // K]), options={"task": lead.task})
            if getattr(env.unwrapped, "image_history", None) is not None:
                self.history[i] = ([obs], [])
            out.append(first_prompt(env, obs, self.processor, self.system_prompt))
        self.busy_s += time.perf_counter() - t0
        return out

    def step(self, moves: list[tuple[int, str, bool]]) -> list[EnvOutcome]:
        """Send each ``(slot, text, finished)`` move's text to env ``slot`` verbatim; ``finished``: the model ended
        the turn itself (else the observation's tokens start with ``END_OF_TURN``)."""
        from PIL import Image

        t0, out = time.perf_counter(), []
        for slot, text, finished in moves:
            obs, reward, terminated, truncated, info = self.envs[slot].step(text)
            valid = bool(info["action"]["valid"])
            if terminated or truncated:
                out.append(EnvOutcome(True, float(reward), valid, valid and info["action"]["name"] == "stop"))
                continue
            if slot in self.history:  # an image window: the next prompt is the whole windowed history again
                observations, actions = self.history[slot]
                observations.append(obs)
                actions.append(text)
                ids, imgs = history_prompt(self.envs[slot], observations, actions, self.processor, self.system_prompt)
                out.append(EnvOutcome(False, float(reward), valid, False, ids, imgs, restart=True))
                continue
            imgs = [Image.fromarray(im) for im in observation_images(obs)]
            msg = {"role": "user", "content": user_content(str(obs["prompt"]), len(imgs))}
            suffix = ("" if finished else END_OF_TURN) + "\n" + \
                self.processor.apply_chat_template([msg], tokenize=False, add_generation_prompt=True)
            out.append(EnvOutcome(False, float(reward), valid, False, list(encode_text(self.processor, suffix, imgs)),
                                  imgs))
        self.busy_s += time.perf_counter() - t0
        return out

    def stats(self) -> dict:
        """``pid``, ``envs`` (made so far), ``busy_s``, this process's CPU seconds ``cpu_s``, and its resident memory
        ``rss_mb`` and peak ``peak_rss_mb`` (Linux ``/proc/self/status``; ``None`` elsewhere)."""
        mem = {}
        try:
            with open("/proc/self/status") as f:
                mem = {k: int(v.split()[0]) / 1024 for k, v in (line.split(":", 1) for line in f)
                       if k in ("VmRSS", "VmHWM")}
        except OSError:
            pass
        cpu = os.times()
        return {"pid": os.getpid(), "envs": len(self.envs), "busy_s": self.busy_s, "cpu_s": cpu.user + cpu.system,
                "rss_mb": mem.get("VmRSS"),
                "peak_rss_mb": mem.get("VmHWM")}


_WORKER_HOST: list[EnvHost] = []  # in a worker process: its one host


def _worker_init(make_host) -> int:
    """First job of a worker: build its host (``make_host()``); returns the worker's pid."""
    _WORKER_HOST[:] = [make_host()]
    return os.getpid()


def _worker_call(method: str, *args):
    return getattr(_WORKER_HOST[0], method)(*args)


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
        workers: env worker processes (0: the envs run in this process). With workers, ``env_factory`` and
            ``processor`` are sent to each worker by cloudpickle; the workers start on first use and stop at
            :meth:`close` (or with this process).
    """

    def __init__(self, env_factory: Callable, processor, generate_turn: Callable[[list[Rollout]], list[Generation]],
                 *, group_size: int, max_new_tokens_per_turn: int, max_completion_length: int,
                 system_prompt: str | None = None, seed: int = 0, rank: int = 0, world_size: int = 1,
                 any_rank: Callable[[bool], bool] | None = None, workers: int = 0):
        self.env_factory, self.processor, self.generate_turn = env_factory, processor, generate_turn
        self.group_size = group_size
        self.max_new_tokens_per_turn = max_new_tokens_per_turn
        self.max_completion_length = max_completion_length
        self.system_prompt = system_prompt
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.any_rank = any_rank
        self.refills = 0
        """Refill seeds this process drew so far (the next is ``refill_seed(seed, refills + 1, rank, world_size)``)."""
        self.workers = check_int("workers", workers, 0)
        self.timings = {"generate_s": 0.0, "env_s": 0.0}
        """Seconds in ``generate_turn`` and on the envs (this process's wall time) since construction."""
        self._host = EnvHost(env_factory, processor, group_size, system_prompt)  # workers=0: the envs live here
        self._pools: list[ProcessPoolExecutor] = []

    def envs(self, n: int) -> list:
        """The first ``n`` envs of this process's pool (made on first use; ``workers=0``: env ``i`` serves rollout
        slot ``i`` of every batch)."""
        return self._host.pool(n)

    def next_refill_seed(self) -> int:
        """Draw the next seed of the refill stream."""
        self.refills += 1
        return refill_seed(self.seed, self.refills, self.rank, self.world_size)

    def _any(self, flag: bool) -> bool:
        """Whether ``flag`` holds on any process (on this one alone without ``any_rank``)."""
        return flag if self.any_rank is None else self.any_rank(flag)

    # --------------------------------------------------------------------------------------------- workers
    def _start_workers(self) -> None:
        from gymnasium.vector.utils import CloudpickleWrapper

        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned workers (PERFORMANCE_NOTES)
        make_host = CloudpickleWrapper(functools.partial(EnvHost, self.env_factory, self.processor, self.group_size,
                                                         self.system_prompt))
        ctx = mp.get_context("spawn")  # a fresh interpreter each: its own GL context, no inherited GL or BLAS state
        # one single-process pool per worker, so that a group's every call reaches the worker holding its envs
        self._pools = [ProcessPoolExecutor(max_workers=1, mp_context=ctx) for _ in range(self.workers)]
        for _ in self._finished({pool.submit(_worker_init, make_host): w for w, pool in enumerate(self._pools)}):
            pass

    def _finished(self, futures: dict) -> Iterator[tuple[int, object]]:
        """``(worker, result)`` of each ``{future: worker}`` as it finishes; a worker's exception is raised here."""
        try:
            for f in as_completed(futures):
                yield futures[f], f.result()
        except BrokenProcessPool as e:
            self.close()
            raise WorkerDied("a rollout worker process ended abruptly (killed, out of memory, or crashed in native "
                             "code); run with rollout_workers=0 to see the error in this process") from e

    def _calls(self, calls: dict) -> Iterator[tuple[int, object]]:
        """Run ``{host: (method, *args)}`` on the hosts and yield ``(host, result)`` as each finishes: host 0 is
        this process's with ``workers=0``, else host ``w`` is worker ``w`` (started on first use)."""
        if not calls:
            return
        if not self.workers:
            for h, (method, *args) in calls.items():
                yield h, getattr(self._host, method)(*args)
            return
        if not self._pools:
            self._start_workers()
        yield from self._finished({self._pools[h].submit(_worker_call, *call): h for h, call in calls.items()})

    def worker_stats(self) -> list[dict]:
        """:meth:`EnvHost.stats` of each worker (of this process with ``workers=0``)."""
        hosts = range(self.workers) if self.workers else [0]
        return [s for _, s in sorted(self._calls({h: ("stats",) for h in hosts}), key=lambda x: x[0])]

    def close(self) -> None:
        """Stop the workers (with their envs); the next rollout starts new ones. This process's envs stay."""
        pools, self._pools = self._pools, []
        for pool in pools:
            pool.shutdown(wait=True, cancel_futures=True)

    # --------------------------------------------------------------------------------------------- episodes
    def rollout_groups(self, seeds: list[int]) -> list[Rollout]:
        """K rollouts of each task seed (group ``g`` is ``[g * K, (g + 1) * K)``), all turns batched; with
        ``any_rank``, turns go on (with no rollouts here) while any process has an active rollout."""
        K, H = self.group_size, max(1, self.workers)
        # group g runs on host g % H as that host's group g // H: rollout i is slot place[i][1] of host place[i][0]
        place = [(g % H, (g // H) * K + k) for g in range(len(seeds)) for k in range(K)]
        on = {h: [i for i in range(len(place)) if place[i][0] == h] for h in range(H)}
        rollouts: list = [None] * len(place)
        t0 = time.perf_counter()
        for h, prompts in self._calls({h: ("start", [seeds[i // K] for i in mine[::K]]) for h, mine in on.items()
                                       if mine}):
            for i, (ids, images) in zip(on[h], prompts):
                env = None if self.workers else self._host.envs[place[i][1]]
                rollouts[i] = Rollout(env=env, ids=ids, prompt_len=len(ids), images=images, first_prompt_len=len(ids))
        self.timings["env_s"] += time.perf_counter() - t0
        while self._any(bool(active := [i for i, r in enumerate(rollouts) if not r.done])):
            t0 = time.perf_counter()
            gens = self.generate_turn([rollouts[i] for i in active])
            t1 = time.perf_counter()
            self.timings["generate_s"] += t1 - t0
            moves: dict = {}
            for i, gen in zip(active, gens):
                r = rollouts[i]
                r.ids += list(gen.token_ids)
                r.mask += [1] * len(gen.token_ids)
                r.logps += list(gen.logprobs)
                r.turns += 1
                moves.setdefault(place[i][0], []).append((i, gen.text, gen.finished))
            for h, outcomes in self._calls({h: ("step", [(place[i][1], text, fin) for i, text, fin in m])
                                            for h, m in moves.items()}):
                for (i, _, _), out in zip(moves[h], outcomes):
                    self._append(rollouts[i], out)
            self.timings["env_s"] += time.perf_counter() - t1
        return rollouts

    def _start(self, env, obs) -> Rollout:
        """The rollout of ``env``'s first observation ``obs`` (:func:`first_prompt`)."""
        ids, images = first_prompt(env, obs, self.processor, self.system_prompt)
        return Rollout(env=env, ids=ids, prompt_len=len(ids), images=images, first_prompt_len=len(ids))

    def _append(self, r: Rollout, out: EnvOutcome) -> None:
        """Append the env's answer to a sampled turn (or finish the rollout). Under an image window the sampled
        turn is closed as a :class:`TurnSample` and the env's whole next prompt becomes the open context."""
        r.valid = r.valid and out.valid
        if r.turn_samples or out.restart:  # (a one-turn episode is its own single sample either way)
            r.turn_samples.append(TurnSample(ids=list(r.ids), prompt_len=r.prompt_len, images=list(r.images),
                                             mask=list(r.mask), logps=list(r.logps)))
        if out.done:
            r.done, r.completed, r.reward, r.stopped = True, True, out.reward, out.stopped
            return
        if out.restart:  # the context the next turn is sampled from, relative to the first prompt
            used = len(out.ids) - r.first_prompt_len + self.max_new_tokens_per_turn
        else:
            used = len(r.ids) - r.prompt_len + len(out.ids) + self.max_new_tokens_per_turn
        if used > self.max_completion_length:
            r.done, r.completed = True, False  # the conversation outgrew its budget mid-episode
            return
        if out.restart:
            r.ids, r.prompt_len, r.images, r.mask, r.logps = list(out.ids), len(out.ids), list(out.images), [], []
            return
        r.ids += out.ids
        r.mask += [0] * len(out.ids)
        r.logps += [0.0] * len(out.ids)
        r.images += out.images

    # --------------------------------------------------------------------------------------------- batch
    def sample_groups(self, seeds: list[int], max_rounds: int) -> SampledGroups:
        """Dynamic sampling: ``len(seeds)`` groups that :func:`~trainers.recipe.filter_groups` keeps.

        Round 1 rolls out ``seeds``; each later round rolls out one refill seed per group still missing
        (the seeds for the next round are drawn at the end of every round). After ``max_rounds`` rounds the
        missing groups are filled with rejected ones, in rejection order. With ``any_rank`` a process whose batch
        is full takes part in the other processes' later rounds with no groups (``rounds`` counts its own).
        """
        K, n_groups = self.group_size, len(seeds)
        before = dict(self.timings)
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
                             all_rewards=[r.reward for g in kept + rejected for r in g],
                             generate_s=self.timings["generate_s"] - before["generate_s"],
                             env_s=self.timings["env_s"] - before["env_s"])
