# CPU demo: full fine-tuning of the tiny random-init Qwen2.5-VL (built offline into runs/tiny_vlm) on a small
# expert set. Make the data first:
#   python -m expert.generate --config configs/data/tiny.yaml --num 64 --out runs/expert_tiny
# then: python -m trainers.sft --config configs/sft/tiny.yaml   (~1 s a step on 2 CPU cores)
model: tiny:runs/tiny_vlm
dataset: runs/expert_tiny
output_dir: runs/sft_tiny
lora:
  enabled: false          # LoRA on a random-init model leaves embeddings and the LM head frozen
learning_rate: 1.0e-3     # a tiny random model needs a high rate; decay it (constant 1e-3 diverged ~500 steps)
lr_scheduler_type: cosine
warmup_steps: 10
max_steps: 100
per_device_train_batch_size: 8
gradient_accumulation_steps: 1
logging_steps: 5
save_steps: 50
save_total_limit: 2
dtype: float32
bf16: false
gradient_checkpointing: false
seed: 0
torch_threads: 1         # shared 2-core machine: 1 thread avoids OpenMP spin-wait slowdowns
