"""Dress rehearsal of the GPU recipe on the CPU: data, one SFT step, one GRPO iteration, at the real layout.

    python benchmarks/dress_rehearsal.py [--out runs/dress_rehearsal] [--model tiny] [--conversations 2]
                                         [--prompts 2] [--k 2] [--keep]

The three shipped GPU configs (``configs/data/default.yaml``, ``configs/sft/qwen2_5_vl_3b.yaml``,
``configs/grpo/qwen2_5_vl_3b.yaml``) are read, and only what a CPU cannot run or a rehearsal need not repeat is
changed; every change is printed and the derived YAMLs are written to ``OUT/configs/``:

- the model: ``tiny:OUT/tiny_vlm``, the tiny random-init Qwen2.5-VL built with the context of the 3B model
  (128,000 tokens, ``trainers.budget.FAMILY_TABLE``) instead of its own 8,192, which 12 turns of 11-14 images
  outgrow; ``--model tiny@336`` builds its processor at 336 px, so that images cost the 3B's 144 tokens each
  (plain ``tiny``: 16 tokens, the processor's 112-px cap);
- the batch: ``--conversations`` SFT conversations in one optimizer step, ``--prompts`` x ``--k`` rollouts in one
  GRPO iteration, one optimizer step per epoch, one sampling round;
- the CPU: float32 weights, no bf16, no vLLM, no tensorboard;
- ``env.invalid_action: reject`` so that every rollout of the untrained model runs all ``max_turns`` turns (the
  worst case the budget check plans for) instead of ending at its first malformed action; set in the data config
  too, which keeps one layout from data to RL (``trainers.layout``; the expert's actions are all valid, so the
  conversations are those of ``terminate``).

The observation layout (4 views + the orthographic views, 336 px, full history, 12 turns) stays the recipe's.
Each phase runs as the project's own command in a child process (``python -m expert.generate`` / ``trainers.sft``
/ ``trainers.grpo``); the script prints each phase's wall time and peak resident memory (the largest process of
the phase, from ``wait4``) and writes them to ``OUT/rehearsal.json``, with GRPO's per-iteration log (rollout,
generation, env and log-prob seconds, turns, images).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import yaml

from trainers.budget import FAMILY_TABLE

ROOT = Path(__file__).resolve().parents[1]
DATA, SFT, GRPO = (ROOT / "configs" / p for p in ("data/default.yaml", "sft/qwen2_5_vl_3b.yaml",
                                                  "grpo/qwen2_5_vl_3b.yaml"))
CPU = {"dtype": "float32", "bf16": False, "report_to": "none"}


def derived_configs(out: Path, model: str, conversations: int, prompts: int, k: int) -> dict[str, tuple[dict, dict]]:
    """``{phase: (config, changes)}``: the shipped configs with the rehearsal's changes applied."""
    tiny = f"{model}:{out / 'tiny_vlm'}"
    data = yaml.safe_load(DATA.read_text())
    data_changes = {"num": conversations, "env": {**data["env"], "invalid_action": "reject"}}
    sft = yaml.safe_load(SFT.read_text())
    sft_changes = {"model": tiny, "dataset": str(out / "data"), "data_config": str(out / "configs" / "data.yaml"),
                   "output_dir": str(out / "sft"), "max_steps": 1, "global_batch_size": conversations,
                   "save_steps": 1000, **CPU}
    grpo = yaml.safe_load(GRPO.read_text())
    grpo_changes = {"model": str(out / "sft" / "final"), "output_dir": str(out / "grpo"), "iterations": 1,
                    "prompts_per_iteration": prompts, "num_generations": k, "per_device_train_batch_size": min(2, k),
                    "optimizer_steps_per_epoch": 1, "max_sampling_rounds": 1, "use_vllm": False,
                    "env": {**grpo["env"], "invalid_action": "reject"}, "save_steps": 1000, **CPU}
    return {"data": ({**data, **data_changes}, data_changes), "sft": ({**sft, **sft_changes}, sft_changes),
            "grpo": ({**grpo, **grpo_changes}, grpo_changes)}


def run_phase(name: str, argv: list[str], log: Path) -> dict:
    """Run one phase's command; its wall seconds, peak RSS (MiB, largest process of the phase) and exit code."""
    print(f"== {name}: {' '.join(argv)}", flush=True)
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)  # wait4, not wait: the child's own peak RSS comes with it
    code = os.waitstatus_to_exitcode(status)
    row = {"phase": name, "wall_s": round(time.perf_counter() - t0, 1), "peak_rss_mib": round(usage.ru_maxrss / 1024),
           "exit": code, "log": str(log)}
    print(f"   {row['wall_s']} s, peak RSS {row['peak_rss_mib']} MiB, exit {code}", flush=True)
    if code:
        sys.exit(f"dress rehearsal: phase {name} failed (exit {code}); see {log}:\n"
                 + "".join(log.read_text().splitlines(keepends=True)[-15:]))
    return row


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/dress_rehearsal", help="run folder (emptied first unless --keep)")
    ap.add_argument("--model", default="tiny", help="tiny (112-px processor) or tiny@PX (PX a multiple of 28)")
    ap.add_argument("--conversations", type=int, default=2, help="SFT conversations (one optimizer step)")
    ap.add_argument("--prompts", type=int, default=2, help="GRPO groups in the iteration")
    ap.add_argument("--k", type=int, default=2, help="rollouts per group")
    ap.add_argument("--keep", action="store_true", help="keep OUT (resume the data, reuse the tiny model)")
    args = ap.parse_args(argv)
    out = (ROOT / args.out).resolve()
    if out.exists() and not args.keep:
        shutil.rmtree(out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    configs = derived_configs(out, args.model, args.conversations, args.prompts, args.k)
    for name, (cfg, changes) in configs.items():
        (out / "configs" / f"{name}.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
        print(f"{name}: the shipped config with {json.dumps(changes)}")
    py = sys.executable
    size = int(args.model.split("@", 1)[1]) if args.model.startswith("tiny@") else 112
    context = FAMILY_TABLE[("Qwen2.5-VL", "3B")][1]
    rows = [
        run_phase("model", [py, "-m", "trainers.tiny", "--out", str(out / "tiny_vlm"), "--image-size", str(size),
                            "--context", str(context)], out / "model.log"),
        run_phase("data", [py, "-m", "expert.generate", "--config", str(out / "configs/data.yaml"),
                           "--out", str(out / "data"), "--no-progress"], out / "data.log"),
        run_phase("sft", [py, "-m", "trainers.sft", "--config", str(out / "configs/sft.yaml")], out / "sft.log"),
        run_phase("grpo", [py, "-m", "trainers.grpo", "--config", str(out / "configs/grpo.yaml")], out / "grpo.log"),
    ]
    metrics = json.loads((out / "grpo" / "metrics.json").read_text())
    report = {"model": args.model, "conversations": args.conversations, "prompts": args.prompts, "k": args.k,
              "phases": rows, "grpo_iterations": metrics.get("iterations", metrics)}
    (out / "rehearsal.json").write_text(json.dumps(report, indent=1))
    print("\n| phase | wall s | peak RSS MiB |\n|---|---|---|")
    for r in rows:
        print(f"| {r['phase']} | {r['wall_s']} | {r['peak_rss_mib']} |")
    print(f"wrote {out / 'rehearsal.json'}")
    return report


if __name__ == "__main__":
    main()
