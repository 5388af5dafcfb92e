# SFT stage of the skill demo (configs/grpo/skill.yaml runs it): full fine-tuning of the tiny random-init VLM
# (1 LM token per image: tiny@28) on the expert conversations of configs/data/skill.yaml, generated first.
model: tiny@28:runs/tiny_vlm_28
dataset: runs/skill/expert
data_config: configs/data/skill.yaml
output_dir: runs/skill/sft
lora:
  enabled: false          # LoRA on a random-init model leaves embeddings and the LM head frozen
learning_rate: 1.0e-3
lr_scheduler_type: cosine
warmup_steps: 10
max_steps: 150           # held-out sign accuracy in a trial run: 0.56 (chance) at 50 steps, 0.98 at 100, 1.0 at 150
per_device_train_batch_size: 8
logging_steps: 25
save_steps: 10            # every checkpoint is a candidate start for GRPO (init_select)
save_total_limit: null
resume: true
seed: 0
torch_threads: 1
adam_beta2: 0.98
