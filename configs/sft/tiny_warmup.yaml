# CPU demo warm start for GRPO: the tiny random-init VLM learns the action syntax (and a mix of "stop now"
# and "edit, then stop") from scripted episodes recorded in the env (trainers.warmup). ~1-2 min on 2 cores.
# Real runs fine-tune on expert data instead (configs/sft/qwen2_5_vl_3b.yaml).
model: tiny:runs/tiny_vlm
dataset: runs/warmup_easy
output_dir: runs/sft_tiny_warmup
scripted_warmup:
  episodes: 64
  env:                     # the recording env (gizmo_gym.env_config.EnvConfig; docs/env.md)
    task_config: configs/grpo/tasks_easy.yaml
    initializer: sam3d
    max_turns: 3           # 0-2 random edits, then stop
    image_size: 112
    ortho: false
  seed: 0
  system_prompt: "Align the asset. Reply with one action tag: update_pose, switch_obs, permute_axis or stop."
learning_rate: 1.0e-3
lr_scheduler_type: cosine
warmup_steps: 10
max_steps: 60
per_device_train_batch_size: 8
logging_steps: 10
save_steps: 1000
save_total_limit: 1
resume: false
seed: 0
torch_threads: 1         # shared 2-core machine: 1 thread avoids OpenMP spin-wait slowdowns
