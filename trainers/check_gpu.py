"""One-command check of a GPU machine: ``python -m trainers.check_gpu [--require-gpu] [--out DIR] [--json PATH]``.

Runs offline (nothing is downloaded: the tiny model is built locally by :mod:`trainers.tiny`) and prints one
``PASS`` / ``FAIL`` / ``SKIP`` line per part, with its time and reason:

1. ``renderer`` — the GL renderer string of the EGL context (:func:`gizmo_gym.render.renderer_info`). A
   software rasterizer (llvmpipe) or a non-NVIDIA renderer is a WARNING, a FAIL with ``--require-gpu``.
2. ``observation`` — the env's default observation (``EnvConfig()``: its default generated task, 448 px)
   rendered by ``ObservationRenderer.render_views`` with ``cloud_splat="gl"`` and ``"cpu"``: median ms of
   ``--repeats`` interleaved calls after warm-up, each call on a new pose (no tile reuse), and the ratio.
3. ``sft`` — one SFT step of the tiny random-init Qwen2.5-VL on CUDA: a few conversations written by
   ``expert.generate`` (``configs/data/tiny.yaml`` cut to 4), ``configs/sft/tiny.yaml`` with one step and the
   precision / attention settings of the GPU config ``configs/sft/qwen2_5_vl_3b.yaml`` (bf16).
4. ``grpo`` — one GRPO iteration of the tiny model on CUDA: ``trainers.grpo.train`` with ``configs/grpo/tiny.yaml``
   cut to 1 iteration of 2 prompts x K = 2 (no SFT warm start) and the settings of ``configs/grpo/qwen2_5_vl_3b.yaml``.

Without CUDA the last two parts are SKIPs ("no CUDA device: skipped ..."); with ``--require-gpu`` they are FAILs.
The exit status is 1 when any part FAILs, else 0. Work files go to a temporary directory (removed at the end) or
to ``--out DIR`` (kept); ``--json PATH`` writes a summary (each part's status, seconds, message and numbers,
the renderer string, the CUDA device).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["PARTS", "Outcome", "cuda_device", "grpo_iteration", "gpu_settings", "main", "observation_timings",
           "check_trained", "renderer_status", "run_checks", "sft_step"]

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
PARTS = ("renderer", "observation", "sft", "grpo")
"""The parts, in the order they run."""
GPU_FIELDS = ("dtype", "bf16", "gradient_checkpointing", "attn_implementation")
"""Run-config fields taken from the GPU configs (``configs/{sft,grpo}/qwen2_5_vl_3b.yaml``) for the CUDA parts."""
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software")
"""Substrings of ``GL_RENDERER`` (lower case) that name a software rasterizer."""


@dataclass
class Outcome:
    """What one part found: ``status`` is ``PASS``, ``FAIL`` or ``SKIP``; ``details`` go to the JSON summary."""

    status: str
    message: str
    details: dict = field(default_factory=dict)
    warning: str | None = None


@dataclass
class CheckContext:
    """What the parts share: the work directory, the strict flag, the CUDA device (None: none) and the repeats."""

    out: Path
    require_gpu: bool
    cuda: str | None
    repeats: int
    warmup: int


def cuda_device() -> str | None:
    """The name of CUDA device 0, or ``None`` when torch sees no CUDA device."""
    import torch

    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else None


def gpu_settings(kind: str) -> tuple[list[str], Path]:
    """``KEY=VALUE`` overrides of :data:`GPU_FIELDS` from ``configs/<kind>/qwen2_5_vl_3b.yaml`` and that path."""
    from gizmo_gym.config import load_config
    from trainers.grpo_trainer import GRPORunConfig
    from trainers.sft import SFTRunConfig

    path = CONFIGS / kind / "qwen2_5_vl_3b.yaml"
    cfg = load_config(path, {"sft": SFTRunConfig, "grpo": GRPORunConfig}[kind])
    return [f"{k}={json.dumps(getattr(cfg, k))}" for k in GPU_FIELDS], path


# ---------------------------------------------------------------------------------------------------- renderer
def renderer_status(info: dict, require_gpu: bool) -> Outcome:
    """PASS for an NVIDIA renderer; otherwise a warning (PASS), or a FAIL with ``require_gpu``."""
    renderer = info.get("GL_RENDERER", "")
    text = f"GL_RENDERER {renderer!r}, GL_VENDOR {info.get('GL_VENDOR', '')!r}, GL_VERSION {info.get('GL_VERSION', '')!r}"
    details = {"renderer": renderer, "vendor": info.get("GL_VENDOR", ""), "version": info.get("GL_VERSION", "")}
    if "nvidia" in (renderer + " " + info.get("GL_VENDOR", "")).lower():
        return Outcome("PASS", text, details)
    software = any(s in renderer.lower() for s in SOFTWARE_RENDERERS)
    problem = ("the GL renderer is a software rasterizer, not a GPU" if software
               else "the GL renderer is not an NVIDIA GPU")
    details["software"] = software
    if require_gpu:
        return Outcome("FAIL", f"{problem}: {text}", details)
    return Outcome("PASS", text, details, warning=f"{problem} ({renderer}); --require-gpu makes this a FAIL")


def check_renderer(ctx: CheckContext) -> Outcome:
    from gizmo_gym.render import renderer_info

    return renderer_status(renderer_info(), ctx.require_gpu)


# ---------------------------------------------------------------------------------------------------- observation
def _poses(state, n: int, seed: int = 0) -> list:
    """``n`` small perturbations of ``state`` (±1 cm, ±5°, ±5 % size): every timed call draws a new state."""
    import numpy as np

    from gizmo_gym.pose import PoseState, euler_zxy_matrix

    rng = np.random.default_rng(seed)
    return [PoseState(state.center + rng.uniform(-0.01, 0.01, 3), state.rotation @ euler_zxy_matrix(*rng.uniform(-5, 5, 3)),
                      state.size * rng.uniform(0.95, 1.05, 3)) for _ in range(n)]


def observation_timings(repeats: int, warmup: int = 2, seed: int = 0) -> dict:
    """Median ms of ``render_views`` for the env's default observation with ``cloud_splat`` ``"gl"`` and ``"cpu"``.

    The env (``make_env(EnvConfig())``) is reset with ``seed``; its task, pose and view selection (as in
    ``GizmoPlacementEnv._observe``) feed one ``ObservationRenderer`` per splat mode. Both renderers render
    the same ``warmup + repeats`` perturbed poses, interleaved; the first ``warmup`` calls are not timed.

    Returns:
        ``gl_ms``, ``cpu_ms`` (medians), ``ratio`` (cpu / gl: > 1 when the GL path is faster), ``images``,
        ``image_size``, ``points``, ``repeats`` (timed calls per mode), ``warmup``, ``auto`` (what the env's
        ``cloud_splat="auto"`` picks here) and ``mean_abs_diff`` (mean |gl - cpu| over every pixel of the last
        observation, 0-255).
    """
    import numpy as np

    from gizmo_gym.env_config import EnvConfig, make_env
    from gizmo_gym.render import ObservationRenderer, get_context
    from gizmo_gym.render.gl_passes import resolve_splat

    env = make_env(EnvConfig())
    renderers = {}
    try:
        env.reset(seed=seed)
        core = env.unwrapped
        task = core.task
        n_frames = min(len(task.frames), core.num_views + core.aux_views)
        main = list(range(min(core.num_views, n_frames)))
        aux = list(range(len(main), n_frames))
        frames = [(f.rgb, f.K, f.cam_to_world) for f in task.frames[:n_frames]]
        for splat in ("gl", "cpu"):
            renderers[splat] = ObservationRenderer(task.scene_points, task.scene_colors, task.asset_vertices,
                                                   task.asset_faces, task.asset_colors, frames,
                                                   image_size=core.image_size, cloud_splat=splat)
        times: dict[str, list[float]] = {s: [] for s in renderers}
        last: dict[str, list] = {}
        for i, state in enumerate(_poses(core.state, warmup + repeats, seed)):
            for splat, r in renderers.items():
                t0 = time.perf_counter()
                last[splat] = r.render_views(state, main_frames=main, aux_frames=aux, ortho_axes=core.ortho_axes)
                if i >= warmup:
                    times[splat].append(time.perf_counter() - t0)
        gl_ms, cpu_ms = (1000 * statistics.median(times[s]) for s in ("gl", "cpu"))
        diff = float(np.mean([np.abs(a.astype(np.int16) - b.astype(np.int16)).mean()
                              for (_, a), (_, b) in zip(last["gl"], last["cpu"])]))
        return {"gl_ms": gl_ms, "cpu_ms": cpu_ms, "ratio": cpu_ms / gl_ms, "images": len(last["gl"]),
                "image_size": core.image_size, "points": int(len(task.scene_points)), "repeats": len(times["gl"]),
                "warmup": warmup, "auto": resolve_splat("auto", get_context()), "mean_abs_diff": diff}
    finally:
        for r in renderers.values():
            r.release()
        env.close()


def check_observation(ctx: CheckContext) -> Outcome:
    t = observation_timings(ctx.repeats, ctx.warmup)
    msg = (f"default observation ({t['images']} images, {t['image_size']} px, {t['points']:,} points): "
           f"gl {t['gl_ms']:.1f} ms, cpu {t['cpu_ms']:.1f} ms, cpu/gl {t['ratio']:.2f} "
           f"(median of {t['repeats']} after {t['warmup']} warm-ups); the env's 'auto' picks {t['auto']}; "
           f"mean |gl - cpu| {t['mean_abs_diff']:.2f}/255")
    return Outcome("PASS", msg, t)


# ---------------------------------------------------------------------------------------------------- training
def _expert_conversations(out: Path, num: int = 4) -> Path:
    """``num`` conversations of ``configs/data/tiny.yaml`` written by ``expert.generate`` into ``out``."""
    from expert.data_config import DataConfig
    from expert.generate import generate
    from trainers.common import apply_overrides

    cfg = apply_overrides(DataConfig.from_yaml(CONFIGS / "data" / "tiny.yaml"),
                          [f"num={num}", f"shard_size={num}", "image_format=jpeg", "workers=1"])
    generate(cfg, out, progress=False, overwrite=True)
    return out


def check_trained(model, device: str, dtype: str) -> tuple[str, str]:
    """``(device type, dtype)`` of the trained model; raises ``RuntimeError`` unless they are the expected ones."""
    p = next(model.parameters())
    got = (p.device.type, str(p.dtype).removeprefix("torch."))
    if got != (device, dtype):
        raise RuntimeError(f"the model trained on {got[0]} in {got[1]}, expected {device} in {dtype}")
    return got


def _cuda_peak_reset() -> None:
    import torch

    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()


def _cuda_peak_gib() -> float | None:
    import torch

    return torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else None


def sft_step(work: Path, device: str = "cuda", conversations: int = 4) -> Outcome:
    """One SFT step of the tiny model on expert conversations with the GPU config's precision and attention.

    ``configs/sft/tiny.yaml`` with ``--set`` overrides (model, dataset, output_dir, ``max_steps=1``, one batch
    of all ``conversations``, no checkpoint) plus :data:`GPU_FIELDS` from ``configs/sft/qwen2_5_vl_3b.yaml``,
    trained by ``trainers.sft.build_trainer(cfg).train()``. FAILs (raises) unless exactly one step ran with a
    finite loss and the model trained on ``device`` in the configured dtype.
    """
    from gizmo_gym.config import load_config
    from trainers import sft
    from trainers.common import apply_overrides, set_torch_threads
    from trainers.tiny import build_tiny_vlm

    tiny = build_tiny_vlm(work / "tiny_vlm")
    data = _expert_conversations(work / "expert_tiny", conversations)
    base = CONFIGS / "sft" / "tiny.yaml"
    gpu, gpu_path = gpu_settings("sft")
    cfg = apply_overrides(load_config(base, sft.SFTRunConfig), [
        f"model={tiny}", f"dataset={data}", f"output_dir={work / 'sft'}", "max_steps=1", "warmup_steps=0",
        f"per_device_train_batch_size={conversations}", "logging_steps=1", "save_steps=1000", "resume=false", *gpu])
    set_torch_threads(cfg.torch_threads)
    trainer = sft.build_trainer(cfg)
    _cuda_peak_reset()
    t0 = time.perf_counter()
    trainer.train()
    step_s = time.perf_counter() - t0
    losses = [h["loss"] for h in trainer.state.log_history if "loss" in h]
    if trainer.state.global_step != 1 or len(losses) != 1 or not math.isfinite(losses[0]):
        raise RuntimeError(f"expected one step with a finite loss, got {trainer.state.global_step} steps, losses {losses}")
    dev, dtype = check_trained(trainer.model, device, cfg.dtype)
    attn = trainer.model.config._attn_implementation
    details = {"step_s": step_s, "loss": losses[0], "device": dev, "dtype": dtype, "bf16": trainer.args.bf16,
               "gradient_checkpointing": cfg.gradient_checkpointing, "attn_implementation": attn,
               "attn_source": str(gpu_path.relative_to(REPO)), "conversations": len(trainer.train_dataset),
               "peak_cuda_gib": _cuda_peak_gib()}
    mem = "" if details["peak_cuda_gib"] is None else f", peak CUDA memory {details['peak_cuda_gib']:.2f} GiB"
    msg = (f"1 step on {dev} in {step_s:.2f} s, loss {losses[0]:.3f}; dtype {dtype}, bf16={trainer.args.bf16}, "
           f"gradient_checkpointing={cfg.gradient_checkpointing}, attn_implementation={attn} (set by "
           f"{details['attn_source']}: {cfg.attn_implementation}; {base.relative_to(REPO)} leaves it null){mem}")
    return Outcome("PASS", msg, details)


def grpo_iteration(work: Path, device: str = "cuda") -> Outcome:
    """One GRPO iteration (2 prompts x K = 2) of the tiny random-init model with the GPU config's precision.

    ``configs/grpo/tiny.yaml`` with ``--set`` overrides (the tiny model, no SFT warm start, ``iterations=1``,
    no held-out tasks, its task config as an absolute path) plus :data:`GPU_FIELDS` from
    ``configs/grpo/qwen2_5_vl_3b.yaml``, run by ``trainers.grpo.train``. FAILs (raises) unless one iteration
    and its optimizer steps ran with finite rewards and the model trained on ``device`` in the configured dtype.
    """
    from gizmo_gym.config import load_config, to_dict
    from trainers import grpo
    from trainers.common import apply_overrides
    from trainers.models import load_model
    from trainers.tiny import build_tiny_vlm

    tiny = build_tiny_vlm(work / "tiny_vlm")
    base = load_config(CONFIGS / "grpo" / "tiny.yaml", grpo.GRPORunConfig)
    env = to_dict(base.env)
    if env.get("task_config"):
        env["task_config"] = str((REPO / env["task_config"]).resolve())  # the YAML's path is relative to the repo
    gpu, gpu_path = gpu_settings("grpo")
    cfg = apply_overrides(base, [
        f"model={tiny}", "init_sft_config=null", f"output_dir={work / 'grpo'}", "iterations=1",
        "prompts_per_iteration=2", "num_generations=2", "per_device_train_batch_size=2", "max_sampling_rounds=1",
        "eval_tasks=0", "save_steps=1000", "resume=false", f"env={json.dumps(env)}", *gpu])
    model = load_model(cfg.model, cfg.dtype, cfg.attn_implementation)
    _cuda_peak_reset()
    t0 = time.perf_counter()
    summary = grpo.train(cfg, model=model)
    iteration_s = time.perf_counter() - t0
    its = summary["iterations"]
    if len(its) != 1 or summary["global_step"] != cfg.max_steps or not math.isfinite(its[0]["reward_mean"]):
        raise RuntimeError(f"expected 1 iteration of {cfg.max_steps} optimizer steps, got {len(its)} iterations, "
                           f"{summary['global_step']} steps")
    dev, dtype = check_trained(model, device, cfg.dtype)
    it = its[0]
    details = {"iteration_s": iteration_s, "rollout_s": it["rollout_s"], "reward_mean": it["reward_mean"],
               "reward_all_sampled": it["reward_all_sampled"], "valid_rate": it["valid_rate"],
               "turns_mean": it["turns_mean"], "optimizer_steps": summary["global_step"], "device": dev,
               "dtype": dtype, "bf16": cfg.bf16, "attn_implementation": model.config._attn_implementation,
               "attn_source": str(gpu_path.relative_to(REPO)), "peak_cuda_gib": _cuda_peak_gib()}
    mem = "" if details["peak_cuda_gib"] is None else f", peak CUDA memory {details['peak_cuda_gib']:.2f} GiB"
    msg = (f"1 iteration ({cfg.prompts_per_iteration} prompts x K={cfg.num_generations}, {summary['global_step']} "
           f"optimizer steps) on {dev} in {iteration_s:.1f} s (rollouts {it['rollout_s']:.1f} s); reward "
           f"{it['reward_mean']:.3f} (a random-init model: expect 0), valid-action rate {it['valid_rate']:.2f}; "
           f"dtype {dtype}, bf16={cfg.bf16}, attn_implementation={details['attn_implementation']}{mem}")
    return Outcome("PASS", msg, details)


def _cuda_part(what: str, run, ctx: CheckContext) -> Outcome:
    if ctx.cuda is None:
        reason = f"no CUDA device: skipped {what}"
        return Outcome("FAIL" if ctx.require_gpu else "SKIP", reason + (" (--require-gpu)" if ctx.require_gpu else ""))
    return run(ctx.out, "cuda")


def check_sft(ctx: CheckContext) -> Outcome:
    return _cuda_part("one bf16 SFT step of the tiny model", sft_step, ctx)


def check_grpo(ctx: CheckContext) -> Outcome:
    return _cuda_part("one bf16 GRPO iteration of the tiny model", grpo_iteration, ctx)


# ---------------------------------------------------------------------------------------------------- driver
def run_checks(ctx: CheckContext) -> dict:
    """Run every part (a part that raises is a FAIL; the others still run), print its line; return the summary."""
    checks = {"renderer": check_renderer, "observation": check_observation, "sft": check_sft, "grpo": check_grpo}
    parts = {}
    for name in PARTS:
        print(f"== {name} ...", flush=True)
        t0 = time.perf_counter()
        try:
            outcome = checks[name](ctx)
        except Exception as exc:  # one part's failure is reported; the next part still runs
            traceback.print_exc()
            outcome = Outcome("FAIL", f"{type(exc).__name__}: {exc}")
        seconds = time.perf_counter() - t0
        print(f"[{name}] {outcome.status} ({seconds:.1f} s): {outcome.message}", flush=True)
        if outcome.warning:
            print(f"WARNING: {outcome.warning}", flush=True)
        parts[name] = {"status": outcome.status, "seconds": seconds, "message": outcome.message,
                       "warning": outcome.warning, **outcome.details}
    return parts


def main(argv: list[str] | None = None) -> int:
    """CLI; returns the exit status (1 when a part FAILed)."""
    ap = argparse.ArgumentParser(prog="python -m trainers.check_gpu", description=__doc__.splitlines()[0])
    ap.add_argument("--require-gpu", action="store_true",
                    help="a software or non-NVIDIA GL renderer and a missing CUDA device are FAILs, not warnings/SKIPs")
    ap.add_argument("--out", default=None, help="work directory (kept); default: a temporary one, removed at the end")
    ap.add_argument("--json", default=None, help="write the summary here")
    ap.add_argument("--repeats", type=int, default=15, help="timed observations per splat mode (default 15)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed observations per splat mode first (default 2)")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        ap.error("--repeats must be >= 1 and --warmup >= 0")
    for var in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE", "TRANSFORMERS_OFFLINE"):
        os.environ.setdefault(var, "1")  # the GPU machine has no network: never try to reach the hub

    t0 = time.perf_counter()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="check_gpu_"))
    out.mkdir(parents=True, exist_ok=True)
    try:
        cuda = cuda_device()
    except Exception as exc:  # a broken torch install: the GL parts still run, the CUDA parts are skipped
        print(f"WARNING: torch.cuda failed ({type(exc).__name__}: {exc}); treating the machine as CUDA-less")
        cuda = None
    print(f"== trainers.check_gpu: CUDA device {cuda or 'none'}; work files in {out}"
          f"{'' if args.out else ' (temporary)'}{'; --require-gpu' if args.require_gpu else ''}", flush=True)
    try:
        parts = run_checks(CheckContext(out=out, require_gpu=args.require_gpu, cuda=cuda, repeats=args.repeats,
                                        warmup=args.warmup))
    finally:
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)
    wall = time.perf_counter() - t0
    code = 1 if any(p["status"] == "FAIL" for p in parts.values()) else 0
    summary = {"exit_code": code, "require_gpu": args.require_gpu, "cuda_device": cuda,
               "renderer": parts["renderer"].get("renderer"), "wall_s": wall,
               "out": str(out) if args.out else None, "parts": parts}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2))
    print("== summary: " + ", ".join(f"{n} {p['status']} ({p['seconds']:.1f} s)" for n, p in parts.items())
          + f"; {wall:.1f} s in all; exit {code}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
