# CPU demo of multi-turn GRPO with the paper's recipe at toy scale (2 prompts x K=8 per iteration).
# From a fresh clone: python -m trainers.grpo --config configs/grpo/tiny.yaml
# (runs the SFT warm start of configs/sft/tiny_warmup.yaml first when runs/sft_tiny_warmup/final is missing).
model: runs/sft_tiny_warmup/final
init_sft_config: configs/sft/tiny_warmup.yaml
output_dir: runs/grpo_tiny
env:                       # the env's options (gizmo_gym.env_config.EnvConfig; docs/env.md)
  initializer: sam3d
  task_config: configs/grpo/tasks_easy.yaml
  max_turns: 3
  num_views: 1
  ortho: false
  image_size: 112
  invalid_action: terminate
  exclude_symmetric: true
system_prompt: "Align the asset. Reply with one action tag: update_pose, switch_obs, permute_axis or stop."
iterations: 4
eval_tasks: 3              # held-out tasks x K rollouts, measured before and after training
prompts_per_iteration: 2
num_generations: 8
temperature: 0.7
max_new_tokens_per_turn: 48
max_completion_length: 1024
max_sampling_rounds: 3
num_iterations: 2
optimizer_steps_per_epoch: 1
per_device_train_batch_size: 8
learning_rate: 1.0e-4       # notes: 3e-4 collapsed the tiny policy, 1e-4 was stable
epsilon: 0.2
epsilon_high: 0.28
delta: 3.0
tis: true
tis_clip: 2.0
save_steps: 1000
resume: false
seed: 0
torch_threads: 1         # shared 2-core machine: 1 thread avoids OpenMP spin-wait slowdowns
