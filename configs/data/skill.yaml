# Expert SFT data of the skill diagnostic (configs/tasks/skill.yaml; docs/training.md "A skill from pixels").
# Each conversation: `translate x = -0.5` or `+0.5` (whichever undoes the start's shift), then `stop`.
# The observation shows what decides the sign at 56 px: the orthographic view along local z with only the
# target's own points as thick white splats (cloud: target, cloud_color, point_radius), no asset surface, no
# gizmo, no captions; the box outline stays.
num: 600
seed: 1                   # conversation i uses task seed 1_000_003 + i; the test tasks are seeds 0, 1, ...
env:                      # the env's options (gizmo_gym.env_config.EnvConfig; docs/env.md); the same layout in
                          # configs/sft/skill.yaml's data, configs/grpo/skill.yaml and configs/eval/skill.yaml
  system_prompt: "Align the asset. Reply with one action tag: update_pose, switch_obs, permute_axis or stop."
  task_config: configs/tasks/skill.yaml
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
initializers: [shift]
inject: false             # two turns: nothing to recover from
history: full
shard_size: 100
image_format: png
workers: 1
