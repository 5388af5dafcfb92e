# Held-out test tasks of the skill diagnostic (docs/training.md "A skill from pixels"): task seeds 0..47 of
# configs/tasks/skill.yaml (the SFT data uses seeds from 1_000_003, GRPO's streams others, validation 900_000+).
#   python -m trainers.evaluate --config configs/eval/skill.yaml --policy hf:runs/skill/grpo/final --out out/skill
#   add --blank-images for the blind control of the same checkpoint
tasks: configs/tasks/skill.yaml
num: 48
first_task: 0
initializers: [stored]    # each task's own x0: the +-0.5 shift of the shift initializer
seed: 0
env:                      # the observation layout of configs/data/skill.yaml (checked by trainers.grpo)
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
report_image_size: 224
report_samples: 4
workers: 1
max_new_tokens: 32          # the per-turn cap of the hf: policies (GRPO's max_new_tokens_per_turn)
