"""trainers.check_gpu: part statuses with and without --require-gpu, the JSON summary, a failing part, and the
CUDA parts' code paths (one bf16 SFT step, one GRPO iteration) run on whatever device this machine has."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trainers import check_gpu

REPO = Path(__file__).resolve().parents[2]
LLVMPIPE = {"GL_RENDERER": "llvmpipe (LLVM 15.0.6, 256 bits)", "GL_VENDOR": "Mesa", "GL_VERSION": "4.5 (Core Profile) Mesa"}
NVIDIA = {"GL_RENDERER": "NVIDIA H100 80GB HBM3/PCIe/SSE2", "GL_VENDOR": "NVIDIA Corporation", "GL_VERSION": "4.6.0 NVIDIA 550"}
RADEON = {"GL_RENDERER": "AMD Radeon RX 7900 (radeonsi)", "GL_VENDOR": "AMD", "GL_VERSION": "4.6 (Core Profile) Mesa"}


@pytest.fixture
def no_cuda(monkeypatch):
    """Run the CLI as on a machine without CUDA (whatever this one has), with the offline variables restored after."""
    monkeypatch.setattr(check_gpu, "cuda_device", lambda: None)
    for var in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE", "TRANSFORMERS_OFFLINE"):
        monkeypatch.setenv(var, "1")


def _run(tmp_path, *flags) -> tuple[int, dict]:
    summary = tmp_path / "summary.json"
    code = check_gpu.main([*flags, "--repeats", "2", "--warmup", "1", "--out", str(tmp_path / "work"),
                           "--json", str(summary)])
    return code, json.loads(summary.read_text())


def _statuses(summary: dict) -> dict:
    return {name: part["status"] for name, part in summary["parts"].items()}


def test_renderer_status_passes_nvidia_and_warns_or_fails_otherwise():
    ok = check_gpu.renderer_status(NVIDIA, require_gpu=True)
    assert (ok.status, ok.warning, ok.details["renderer"]) == ("PASS", None, NVIDIA["GL_RENDERER"])
    soft = check_gpu.renderer_status(LLVMPIPE, require_gpu=False)
    assert soft.status == "PASS" and soft.details["software"] is True
    assert soft.warning.startswith("the GL renderer is a software rasterizer") and "--require-gpu" in soft.warning
    strict = check_gpu.renderer_status(LLVMPIPE, require_gpu=True)
    assert strict.status == "FAIL" and strict.warning is None and "llvmpipe" in strict.message
    other = check_gpu.renderer_status(RADEON, require_gpu=False)
    assert other.status == "PASS" and other.details["software"] is False and "not an NVIDIA GPU" in other.warning
    assert check_gpu.renderer_status(RADEON, require_gpu=True).status == "FAIL"


def test_without_cuda_the_gl_parts_run_and_the_cuda_parts_skip(tmp_path, no_cuda, capsys):
    from gizmo_gym.render import renderer_info

    code, summary = _run(tmp_path)
    out = capsys.readouterr().out
    info = renderer_info()
    software = check_gpu.renderer_status(info, require_gpu=False).warning is not None
    assert code == 0 and summary["exit_code"] == 0
    assert _statuses(summary) == {"renderer": "PASS", "observation": "PASS", "sft": "SKIP", "grpo": "SKIP"}
    assert summary["renderer"] == info["GL_RENDERER"] and summary["cuda_device"] is None
    assert "[renderer] PASS" in out and repr(info["GL_RENDERER"]) in out
    assert ("WARNING: the GL renderer is" in out) == software
    assert "[sft] SKIP" in out and "no CUDA device: skipped one bf16 SFT step of the tiny model" in out
    assert "[grpo] SKIP" in out and "no CUDA device: skipped one bf16 GRPO iteration of the tiny model" in out
    obs = summary["parts"]["observation"]
    # the env's default observation: the main pair and the three orthographic views at 448 px
    assert (obs["images"], obs["image_size"], obs["repeats"], obs["warmup"]) == (5, 448, 2, 1)
    assert obs["gl_ms"] > 0 and obs["cpu_ms"] > 0 and obs["ratio"] == pytest.approx(obs["cpu_ms"] / obs["gl_ms"])
    assert obs["auto"] == ("cpu" if "llvmpipe" in info["GL_RENDERER"].lower() else "gl")
    assert 0 < obs["mean_abs_diff"] < 20  # the two splat paths draw the same pictures, up to splat edges
    assert all(p["seconds"] >= 0 for p in summary["parts"].values())
    assert f"{obs['gl_ms']:.1f} ms" in out and f"{obs['cpu_ms']:.1f} ms" in out


def test_require_gpu_turns_skips_and_a_software_renderer_into_failures(tmp_path, no_cuda, capsys):
    from gizmo_gym.render import renderer_info

    code, summary = _run(tmp_path, "--require-gpu")
    out = capsys.readouterr().out
    nvidia = "nvidia" in (renderer_info()["GL_RENDERER"] + renderer_info()["GL_VENDOR"]).lower()
    assert code == 1 and summary["exit_code"] == 1 and summary["require_gpu"] is True
    assert _statuses(summary) == {"renderer": "PASS" if nvidia else "FAIL", "observation": "PASS", "sft": "FAIL",
                                  "grpo": "FAIL"}
    assert summary["parts"]["sft"]["message"] == "no CUDA device: skipped one bf16 SFT step of the tiny model (--require-gpu)"
    assert "[grpo] FAIL" in out and "WARNING" not in out


def test_a_part_that_raises_fails_the_run_and_the_other_parts_still_run(tmp_path, no_cuda, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("the observation broke")

    monkeypatch.setattr(check_gpu, "observation_timings", broken)
    code, summary = _run(tmp_path)
    out = capsys.readouterr().out
    assert code == 1 and summary["exit_code"] == 1
    assert _statuses(summary) == {"renderer": "PASS", "observation": "FAIL", "sft": "SKIP", "grpo": "SKIP"}
    assert summary["parts"]["observation"]["message"] == "RuntimeError: the observation broke"
    assert "[observation] FAIL" in out and out.index("[observation] FAIL") < out.index("[sft] SKIP")


@pytest.mark.skipif(torch.cuda.is_available(), reason="with CUDA the command also trains (minutes)")
def test_the_command_exits_0_here_and_removes_its_temporary_directory(tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    run = subprocess.run([sys.executable, "-m", "trainers.check_gpu", "--repeats", "1", "--warmup", "0",
                          "--json", str(tmp_path / "s.json")], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    work = re.search(r"work files in (\S+) \(temporary\)", run.stdout).group(1)
    assert not Path(work).exists()
    assert re.findall(r"^\[(\w+)\] (\w+) ", run.stdout, re.M) == [
        ("renderer", "PASS"), ("observation", "PASS"), ("sft", "SKIP"), ("grpo", "SKIP")]
    assert _statuses(json.loads((tmp_path / "s.json").read_text()))["grpo"] == "SKIP"


def test_check_trained_names_the_device_and_dtype_it_found():
    layer = torch.nn.Linear(2, 2).to(torch.bfloat16)
    assert check_gpu.check_trained(layer, "cpu", "bfloat16") == ("cpu", "bfloat16")
    with pytest.raises(RuntimeError, match="trained on cpu in bfloat16, expected cuda in bfloat16"):
        check_gpu.check_trained(layer, "cuda", "bfloat16")
    with pytest.raises(RuntimeError, match="expected cpu in float32"):
        check_gpu.check_trained(layer, "cpu", "float32")


# The CUDA parts' code, run here on this machine's device: what the GPU machine runs, minus the device.
DEVICE = "cuda" if torch.cuda.is_available() else "cpu"


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("check_gpu_work")


def test_sft_step_trains_one_bf16_step_with_the_gpu_configs_attention(work):
    outcome = check_gpu.sft_step(work, DEVICE, conversations=2)
    d = outcome.details
    assert outcome.status == "PASS"
    assert (d["device"], d["dtype"], d["bf16"], d["gradient_checkpointing"], d["attn_implementation"]) == \
        (DEVICE, "bfloat16", True, True, "sdpa")
    assert d["attn_source"] == "configs/sft/qwen2_5_vl_3b.yaml" and d["conversations"] == 2
    assert 5.0 < d["loss"] < 9.0  # a random-init model over a ~1k vocabulary: about ln(1024) = 6.9
    assert (d["peak_cuda_gib"] is None) == (DEVICE == "cpu")
    assert (work / "expert_tiny" / "manifest.json").is_file() and (work / "tiny_vlm" / "config.json").is_file()


def test_grpo_iteration_runs_one_iteration_of_two_prompts_times_two(work):
    outcome = check_gpu.grpo_iteration(work, DEVICE)
    d = outcome.details
    assert outcome.status == "PASS"
    assert (d["device"], d["dtype"], d["bf16"], d["attn_implementation"]) == (DEVICE, "bfloat16", True, "sdpa")
    assert d["optimizer_steps"] == 2  # num_iterations = 2 epochs over the batch, one optimizer step each
    assert math.isfinite(d["reward_mean"]) and d["reward_mean"] == 0.0 and d["valid_rate"] == 0.0  # random init
    assert "reward 0.000" in outcome.message and json.loads((work / "grpo" / "metrics.json").read_text())["global_step"] == 2
