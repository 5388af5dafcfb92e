# GPU: GRPO of the SFT'd Qwen2.5-VL-3B policy with the paper's values (Sec. 2.3.5): >= 40 prompts x K = 8
# = 320 trajectories per iteration, 12 turns, up to 4 views, temperature 0.7, DAPO loss with clip-higher
# and dual clip, no std normalisation, no KL, 2 epochs per batch, TIS with vLLM log-probs.
# Launch (8 GPUs, vLLM colocated):
#   accelerate launch --num_processes 8 --config_file <your accelerate/deepspeed yaml> \
#       -m trainers.grpo --config configs/grpo/qwen2_5_vl_3b.yaml
model: runs/sft_qwen2_5_vl_3b/final   # or a hub id, e.g. Qwen/Qwen2.5-VL-3B-Instruct
output_dir: runs/grpo_qwen2_5_vl_3b
env:                          # the env's options (gizmo_gym.env_config.EnvConfig; docs/env.md); the observation
                              # layout is configs/data/default.yaml's (the SFT data): trainers.grpo checks it
  initializer: boxer          # train on the initializer used at inference (paper Table 3)
  max_turns: 12
  num_views: 4
  aux_views: 0
  ortho: true
  image_size: 336             # the paper's full history h_t fits 32,768 tokens at 336 px, not at 448 (--plan;
                              # docs/training.md "Token budget")
  invalid_action: terminate
  exclude_symmetric: true
lora:
  enabled: true
  r: 64
  alpha: 128
  dropout: 0.0
iterations: 200
prompts_per_iteration: 40
num_generations: 8
temperature: 0.7
max_new_tokens_per_turn: 160
max_completion_length: 32768
max_sampling_rounds: 8
num_iterations: 2
optimizer_steps_per_epoch: 4
per_device_train_batch_size: 2   # 40 prompts x 8 on 8 processes: 40 rollouts a rank, 20 micro-batches, 4 steps
learning_rate: 1.0e-6
lr_scheduler_type: constant
epsilon: 0.2
epsilon_high: 0.28
delta: 3.0
tis: true
tis_clip: 2.0
use_vllm: true
vllm_mode: colocate
vllm_gpu_memory_utilization: 0.35
dtype: bfloat16
bf16: true
gradient_checkpointing: true
attn_implementation: sdpa
save_steps: 20
save_total_limit: 3
report_to: tensorboard
seed: 0
