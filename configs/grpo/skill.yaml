# The skill demo (docs/training.md "A skill from pixels"), one command from a fresh clone:
#   python -m trainers.grpo --config configs/grpo/skill.yaml
# 1. expert data (configs/data/skill.yaml) and SFT (configs/sft/skill.yaml) when runs/skill/sft/final is missing;
# 2. GRPO starts from a model with partial skill, so that it has something to add: the SFT checkpoints are scored
#    in step order on 48 validation tasks; the skill appears between two of them (within a few steps), and 6
#    bisection steps on the segment between the last one below the target and the first one past it find the
#    point nearest init_select's target (trainers.heldout.InitSelection; written to runs/skill/grpo/start/);
# 3. held-out test tasks (configs/eval/skill.yaml): reward curve per iteration, then the table of noop, random,
#    the start, the final policy and the final policy with its images blanked, in runs/skill/grpo/heldout/.
model: runs/skill/sft/final
init_sft_config: configs/sft/skill.yaml
init_select:
  target_reward: 0.85     # partial skill: between the blind policy (9/16: right sign half the time) and the
                          # expert (9/8); 48 tasks, so that a sign bias alone rarely reaches it
  tasks: 48
  first_task: 900000
  bisect_steps: 6         # the segment between the two checkpoints around the target, to 1/64 of its length
eval_config: configs/eval/skill.yaml
curve_every: 2
output_dir: runs/skill/grpo
env:                      # the observation layout of configs/data/skill.yaml
  task_config: configs/tasks/skill.yaml
  initializer: null       # each task's own x0 (the shift initializer of the task config)
  exclude_symmetric: false
  system_prompt: "Align the asset. Reply with one action tag: update_pose, switch_obs, permute_axis or stop."
  image_size: 56
  max_turns: 2
  num_views: 1
  ortho: true
  ortho_axes: [z]
  overlay_asset: false
  overlay_gizmo: false
  captions: false
  cloud: target
  cloud_color: [255, 255, 255]
  point_radius: 0.01      # 1 cm splats: the points are drawn as a solid shape at 56 px
iterations: 16
eval_tasks: 0
prompts_per_iteration: 4
num_generations: 8
temperature: 0.7
max_new_tokens_per_turn: 32
max_completion_length: 512      # worst case 324 tokens after the first prompt (`--plan`)
max_sampling_rounds: 3
num_iterations: 2
optimizer_steps_per_epoch: 1
per_device_train_batch_size: 8
learning_rate: 1.0e-4      # 3e-4 lowered a skilled start from 1.125 to 0.82 within 16 iterations here
epsilon: 0.2
epsilon_high: 0.28
delta: 3.0
tis: true
tis_clip: 2.0
save_steps: 1000
resume: false
seed: 0
torch_threads: 1
