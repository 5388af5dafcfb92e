"""Global batch semantics with more than one process: the config arithmetic, TRL's sampler handing each process
whole groups, per-process refill streams, rollout loops in lock-step, and (slow) real 2-process runs of the tiny
GRPO and SFT configs under ``accelerate launch`` on CPU (gloo), compared with one process.

``accelerate launch --cpu --num_processes 2`` starts a single process (multi-CPU there means MPI); on a machine
without GPUs ``--multi_gpu --num_processes 2`` starts two through torchrun and they talk over gloo.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from scripted_env import ScriptedEnvFactory  # noqa: E402

from trainers.config import ConfigError  # noqa: E402
from trainers.generation import Generation  # noqa: E402
from trainers.grpo_trainer import GRPORunConfig, grpo_args  # noqa: E402
from gizmo_gym.sharding import SEED_STRIDE  # noqa: E402
from trainers.rollouts import RolloutCollector, dataset_task_seeds, refill_seed  # noqa: E402
from trainers.sft import SFTRunConfig  # noqa: E402

HERE = Path(__file__).parent
REPO = HERE.parents[1]
RUN = HERE / "world_size_run.py"
TIMEOUT = 420  # a deadlocked run fails here instead of hanging the suite


def _grpo(**kw):
    base = dict(model="m", output_dir="o", prompts_per_iteration=8, num_generations=4,
                per_device_train_batch_size=4, optimizer_steps_per_epoch=1)
    base.update(kw)
    return GRPORunConfig(**base)


# ------------------------------------------------------------------------------------------- arithmetic
@pytest.mark.parametrize("W, prompts, spg", [(1, 8, 8), (2, 4, 4), (4, 2, 2)])
def test_each_process_takes_its_share_of_the_global_batch(W, prompts, spg):
    cfg = _grpo()  # 8 prompts x K=4 = 32 rollouts per iteration over the whole job, micro-batches of 4
    rb = cfg.rank_batch(W)
    assert (rb.prompts, rb.rollouts, rb.steps_per_generation, rb.gradient_accumulation_steps) == \
        (prompts, prompts * 4, spg, spg)
    args = grpo_args(cfg, world_size=W)
    assert (args.steps_per_generation, args.gradient_accumulation_steps) == (spg, spg)
    # TRL's generation batch is per_device_train_batch_size x W x steps_per_generation: the job's 32 for any W
    assert args.per_device_train_batch_size * W * args.steps_per_generation == rb.generation_batch_size == 32
    halves = _grpo(optimizer_steps_per_epoch=2).rank_batch(W)  # two optimizer steps per epoch
    assert (halves.steps_per_generation, halves.gradient_accumulation_steps) == (spg, spg // 2)


def test_a_batch_that_does_not_divide_over_the_processes_is_one_config_error():
    with pytest.raises(ConfigError, match="prompts_per_iteration 6 does not divide over 4 processes") as e:
        grpo_args(_grpo(prompts_per_iteration=6), world_size=4)
    assert "\n" not in str(e.value) and str(e.value).endswith("use a multiple of 4")
    # 4 prompts x K=2 = 8 rollouts fill one micro-batch of 8 on one process, but not 4 on each of two
    cfg = _grpo(prompts_per_iteration=4, num_generations=2, per_device_train_batch_size=8)
    assert cfg.rank_batch(1).steps_per_generation == 1
    with pytest.raises(ConfigError, match="= 4 rollouts on each of 2 processes must be a multiple of "
                                          "per_device_train_batch_size = 8"):
        cfg.rank_batch(2)
    cfg = _grpo(optimizer_steps_per_epoch=4)  # 8 micro-batches on one process, 2 on each of four
    assert cfg.rank_batch(1).gradient_accumulation_steps == 2
    with pytest.raises(ConfigError, match="2 micro-batches per epoch on each of 4 processes do not split into 4"):
        cfg.rank_batch(4)


def test_trls_sampler_hands_each_process_whole_groups_of_distinct_tasks():
    """TRL's own ``_get_train_sampler`` and accelerate's batch sharding, as the trainer's data loader uses them."""
    from accelerate.data_loader import BatchSamplerShard
    from torch.utils.data import BatchSampler
    from trl import GRPOTrainer

    from trainers.grpo import task_seed_dataset

    cfg = _grpo(iterations=3)
    data = task_seed_dataset(cfg.prompts_per_iteration * cfg.iterations, cfg.seed)
    K = cfg.num_generations
    for W in (1, 2, 4):
        args = grpo_args(cfg, world_size=W)
        args = SimpleNamespace(  # GRPOConfig's own formula, as it is on W processes
            generation_batch_size=args.per_device_train_batch_size * W * args.steps_per_generation,
            steps_per_generation=args.steps_per_generation, seed=args.seed)
        fake = SimpleNamespace(num_generations=K, num_iterations=cfg.num_iterations, shuffle_dataset=False,
                               args=args, train_dataset=data)
        sampler = GRPOTrainer._get_train_sampler(fake, data)
        per_rank = cfg.per_device_train_batch_size * args.steps_per_generation  # the loader's batch per process
        shards = [list(BatchSamplerShard(BatchSampler(sampler, per_rank, drop_last=False), num_processes=W,
                                         process_index=r)) for r in range(W)]
        # the first generation batch of each iteration (TRL repeats it num_iterations x steps_per_generation times)
        every = cfg.num_iterations * args.steps_per_generation
        for it in range(cfg.iterations):
            tasks = []
            for r in range(W):
                rows = [data[i]["task_seed"] for i in shards[r][it * every]]
                groups = [rows[g * K:(g + 1) * K] for g in range(len(rows) // K)]
                assert len(rows) == cfg.rank_batch(W).rollouts and all(len(set(g)) == 1 for g in groups)
                tasks += [g[0] for g in groups]
            base = dataset_task_seeds(cfg.seed, 24)[it * 8:(it + 1) * 8]
            assert tasks == base  # the iteration's 8 tasks, each on exactly one process


def test_refill_streams_of_the_processes_are_disjoint_and_one_process_keeps_its_stream():
    assert [refill_seed(3, j) for j in (1, 2, 3)] == [4 * SEED_STRIDE + 1, 4 * SEED_STRIDE + 2, 4 * SEED_STRIDE + 3]
    assert [refill_seed(3, j, 0, 1) for j in (1, 2, 3)] == [refill_seed(3, j) for j in (1, 2, 3)]
    for W in (2, 4):
        streams = [[refill_seed(3, j, r, W) for j in range(1, 51)] for r in range(W)]
        flat = sorted(s for st in streams for s in st)
        assert flat == list(range(4 * SEED_STRIDE + 1, 4 * SEED_STRIDE + 1 + 50 * W))  # interleaved, no gaps
    with pytest.raises(ValueError, match="rank 2 is not a process of world_size 2"):
        refill_seed(0, 1, 2, 2)


def test_sft_global_batch_size_fixes_the_batch_and_the_old_fields_keep_their_meaning():
    kw = dict(model="m", dataset="d", output_dir="o")
    cfg = SFTRunConfig(**kw, per_device_train_batch_size=2, global_batch_size=16)
    assert [cfg.accumulation_steps(W) for W in (1, 2, 4)] == [8, 4, 2]  # 2 x accumulation x W = 16
    old = SFTRunConfig(**kw, per_device_train_batch_size=2, gradient_accumulation_steps=3)
    assert [old.accumulation_steps(W) for W in (1, 2, 4)] == [3, 3, 3]  # the batch is 2 x 3 x W
    with pytest.raises(ConfigError, match="global_batch_size 16 is not a multiple of per_device_train_batch_size 2 "
                                          "x 3 processes"):
        cfg.accumulation_steps(3)
    with pytest.raises(ConfigError, match="global_batch_size 16 and gradient_accumulation_steps 2: set one of them"):
        SFTRunConfig(**kw, global_batch_size=16, gradient_accumulation_steps=2)


def test_a_generation_batch_that_is_not_this_process_share_of_whole_groups_is_refused(tiny_vlm_dir, tmp_path):
    from trainers.grpo import build_trainer

    cfg = GRPORunConfig(model=str(tiny_vlm_dir), output_dir=str(tmp_path), iterations=1, prompts_per_iteration=2,
                        num_generations=2, per_device_train_batch_size=2, system_prompt="Place it.")
    trainer = build_trainer(cfg, env_factory=ScriptedEnvFactory(lambda *a: (1, 0.5, None), 2))
    trainer.model.train()
    with pytest.raises(ConfigError, match=r"the rows of a group of 2 hold different tasks: \[7919, 7920, 7920, 7921\]"):
        trainer._generate_and_score_completions([{"task_seed": s} for s in (7919, 7920, 7920, 7921)])
    with pytest.raises(ConfigError, match="this process got 2 rows, not its 2 groups x K=2"):
        trainer._generate_and_score_completions([{"task_seed": 7919}] * 2)


# ------------------------------------------------------------------------------------------- lock-step
def test_rollout_loops_of_two_processes_stay_in_lock_step(tiny_vlm_dir):
    """Two collectors in two threads, joined by a barrier-based ``any_rank``: rank 0's episodes last 3 turns,
    rank 1's 1 turn, and rank 1 needs 3 sampling rounds where rank 0 needs 2. Both call the sampler equally often
    (a deadlock would break the barrier's timeout)."""
    from trainers.models import load_processor

    flags, barrier = [False, False], threading.Barrier(2, timeout=30)

    def any_rank(rank):
        def reduce(flag):
            flags[rank] = flag
            barrier.wait()
            out = any(flags)
            barrier.wait()
            return out
        return reduce

    def plan(rank):
        kept_from = 1 if rank == 0 else 2  # groups before this are same-level (rejected)

        def f(seed, j, history):
            order = list(dict.fromkeys([s for _, s in history] + [seed]))
            mixed = order.index(seed) >= kept_from
            return (3 if rank == 0 else 1), (0.25 + 0.5 * j if mixed else 0.5), None
        return f

    calls, results, envs = [[], []], [None, None], [ScriptedEnvFactory(plan(r), 2) for r in (0, 1)]

    def run(rank):
        def generate(rollouts):
            calls[rank].append(len(rollouts))
            return [Generation([5], [-0.5], "text", True) for _ in rollouts]

        col = RolloutCollector(envs[rank], load_processor(str(tiny_vlm_dir)), generate, group_size=2,
                               max_new_tokens_per_turn=4, max_completion_length=512, system_prompt="Place it.",
                               seed=0, rank=rank, world_size=2, any_rank=any_rank(rank))
        results[rank] = col.sample_groups([dataset_task_seeds(0, 2)[rank]], max_rounds=4)

    threads = [threading.Thread(target=run, args=(r,)) for r in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not barrier.broken and all(r is not None for r in results)
    # round 1: 3 turns (rank 1 idle after its first); round 2: 3 turns; round 3: rank 1 alone, 1 turn
    assert calls == [[2, 2, 2, 2, 2, 2, 0], [2, 0, 0, 2, 0, 0, 2]]
    assert [(r.rounds, r.sampled, r.unfilled) for r in results] == [(2, 2, 0), (3, 3, 0)]
    resets = [[s for _, s in e.resets] for e in envs]
    assert resets[0] == [7919] * 2 + [refill_seed(0, 1, 0, 2)] * 2
    assert resets[1] == [7920] * 2 + [refill_seed(0, 1, 1, 2)] * 2 + [refill_seed(0, 2, 1, 2)] * 2
    assert not set(resets[0]) & set(resets[1])


# ------------------------------------------------------------------------------------------- 2 processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(out: Path, processes: int, *args: str) -> tuple[list[dict], float]:
    """Run world_size_run.py in ``processes`` processes (``accelerate launch`` when more than one); return each
    rank's JSON and the wall time. The whole process group is killed on timeout, so a deadlock fails the test."""
    import time

    out.mkdir(parents=True)
    cmd = [sys.executable, str(RUN), *args[:1], str(out), *args[1:]]
    if processes > 1:
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(processes),
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
               "--main_process_port", str(_free_port()), *cmd[1:]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        log, _ = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        log, _ = proc.communicate()
        pytest.fail(f"{processes}-process run did not finish in {TIMEOUT} s (deadlock?):\n{log[-3000:]}")
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, log[-3000:]
    print(f"{processes}-process {args[0]} run: {wall:.1f} s")
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(processes)], wall


GRPO_SET = ["--set", "iterations=1", "prompts_per_iteration=2", "num_generations=2", "per_device_train_batch_size=2",
            "max_new_tokens_per_turn=8", "max_sampling_rounds=3"]


@pytest.fixture(scope="module")
def grpo_runs(tiny_vlm_dir, tmp_path_factory):
    """configs/grpo/tiny.yaml cut down (2 prompts x K=2, one iteration) with the scripted env of
    world_size_run.py, in one process and in two."""
    root = tmp_path_factory.mktemp("grpo_ws")
    one, _ = _launch(root / "one", 1, "grpo", str(tiny_vlm_dir), "--scripted", *GRPO_SET)
    two, _ = _launch(root / "two", 2, "grpo", str(tiny_vlm_dir), "--scripted", *GRPO_SET)
    return one, two


@pytest.mark.slow
def test_two_processes_roll_out_the_one_process_batch_between_them(grpo_runs):
    (one,), two = grpo_runs
    assert [r["world_size"] for r in two] == [2, 2]
    assert one["args"] == {"steps_per_generation": 2, "gradient_accumulation_steps": 2, "generation_batch_size": 4,
                           "per_device_train_batch_size": 2}
    assert two[0]["args"] == two[1]["args"] == {**one["args"], "steps_per_generation": 1,
                                                "gradient_accumulation_steps": 1}
    it1, its = one["iteration_log"][0], [r["iteration_log"][0] for r in two]
    assert its[0] == its[1]  # the reduced log is the same on both processes
    # one process: both tasks, 4 rollouts; two: one task each (its own), 2 + 2 rollouts
    assert [(p["seeds"], p["rollouts"]) for p in it1["ranks"]] == [([7919, 7920], 4)]
    assert [(p["rank"], p["seeds"], p["rollouts"]) for p in its[0]["ranks"]] == [(0, [7919], 2), (1, [7920], 2)]
    assert one["global_step"] == two[0]["global_step"] == two[1]["global_step"] == 2
    # held-out rewards: every process returns all 3 tasks x K, each task rolled out on one process only
    expected = [0.0, 0.0625, 0.125, 0.1875, 0.25, 0.3125]
    assert one["held_out"] == two[0]["held_out"] == two[1]["held_out"] == expected
    assert one["held_out_resets"] == [555_000] * 2 + [555_001] * 2 + [555_002] * 2
    assert [r["held_out_resets"] for r in two] == [[555_000] * 2 + [555_002] * 2, [555_001] * 2]


@pytest.mark.slow
def test_both_processes_hold_the_same_trained_parameters(grpo_runs):
    _, two = grpo_runs
    assert two[0]["before"] == two[1]["before"]
    assert two[0]["after"] == two[1]["after"] != two[0]["before"]  # trained, and identically


@pytest.mark.slow
def test_unequal_turns_and_rounds_neither_deadlock_nor_desynchronise_and_metrics_cover_both(grpo_runs):
    _, (r0, r1) = grpo_runs
    # rank 0: 3-turn episodes, 2 rounds; rank 1: 1-turn episodes, 3 rounds; both call the sampler 7 times
    assert r0["generate_calls"] == [2, 2, 2, 2, 2, 2, 0] and r1["generate_calls"] == [2, 0, 0, 2, 0, 0, 2]
    assert r0["resets"] == [7919] * 2 + [refill_seed(0, 1, 0, 2)] * 2
    assert r1["resets"] == [7920] * 2 + [refill_seed(0, 1, 1, 2)] * 2 + [refill_seed(0, 2, 1, 2)] * 2
    it = r0["iteration_log"][0]
    assert [(p["rounds"], p["groups_sampled"], p["turns_mean"]) for p in it["ranks"]] == [(2, 2, 3.0), (3, 3, 1.0)]
    assert (it["groups_sampled"], it["rejected"], it["rounds"], it["unfilled_groups"]) == \
        (5, {"incomplete": 0, "same_level": 3}, 3, 0)
    assert it["turns_mean"] == 2.0 and it["reward_mean"] == 0.5
    # the dapo normaliser counts both processes' action tokens
    b0, b1 = r0["batches"][0], r1["batches"][0]
    assert b0["num_items_in_batch"] == b1["num_items_in_batch"] == b0["own_action_tokens"] + b1["own_action_tokens"]
    assert b0["own_action_tokens"] != b1["own_action_tokens"]


@pytest.mark.slow
def test_sft_global_batch_is_the_same_on_one_and_two_processes(tiny_vlm_dir, tmp_path):
    from fixtures import conversation_dataset

    data = tmp_path / "data"
    conversation_dataset(8, seed=0).save_to_disk(str(data))
    sets = ["--set", "max_steps=2", "per_device_train_batch_size=1", "global_batch_size=4"]
    (one,), _ = _launch(tmp_path / "one", 1, "sft", str(tiny_vlm_dir), str(data), *sets)
    two, _ = _launch(tmp_path / "two", 2, "sft", str(tiny_vlm_dir), str(data), *sets)
    assert one["args"] == {"per_device_train_batch_size": 1, "gradient_accumulation_steps": 4, "world_size": 1}
    assert [r["args"] for r in two] == [{"per_device_train_batch_size": 1, "gradient_accumulation_steps": 2,
                                         "world_size": 2}] * 2
    # each optimizer step trains on the same 4 conversations: 4 micro-batches here, 2 on each process there
    steps_one = [sorted(sum(one["micro_batches"][4 * s:4 * s + 4], [])) for s in range(2)]
    steps_two = [sorted(sum(two[0]["micro_batches"][2 * s:2 * s + 2] + two[1]["micro_batches"][2 * s:2 * s + 2], []))
                 for s in range(2)]
    assert [len(s) for s in steps_two] == [4, 4] and steps_two == steps_one
    assert len(set(steps_one[0] + steps_one[1])) == 8  # one epoch of 8 distinct conversations
    assert two[0]["after"] == two[1]["after"] != two[0]["before"]
    assert two[0]["losses"] == pytest.approx(one["losses"], abs=1e-5)
    assert all(abs(two[0]["params"][k] - v) < 1e-4 for k, v in one["params"].items())  # the same update
