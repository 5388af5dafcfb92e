# GPU: LoRA SFT of Qwen2.5-VL-3B-Instruct on the expert mixture (paper Sec. 2.3.4).
# Launch: accelerate launch --num_processes 8 -m trainers.sft --config configs/sft/qwen2_5_vl_3b.yaml
# (add `deepspeed: configs/sft/ds_zero2.json` for ZeRO-2; full fine-tuning: lora.enabled false).
model: Qwen/Qwen2.5-VL-3B-Instruct
dataset: runs/expert_full
data_config: configs/data/default.yaml   # generated first when runs/expert_full is missing or incomplete
output_dir: runs/sft_qwen2_5_vl_3b
lora:
  enabled: true
  r: 64
  alpha: 128
  dropout: 0.05
  target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
learning_rate: 1.0e-4
lr_scheduler_type: cosine
warmup_steps: 100
num_train_epochs: 2
max_steps: -1
per_device_train_batch_size: 1
global_batch_size: 64     # conversations per optimizer step for the whole job (accumulation = 64 / processes)
max_length: null          # 12 turns x 4 views of 336 px (< 32k tokens) fit Qwen2.5-VL's context; never cut late turns
logging_steps: 10
save_steps: 500
save_total_limit: 3
dtype: bfloat16
bf16: true
gradient_checkpointing: true
attn_implementation: sdpa
report_to: tensorboard
seed: 0
