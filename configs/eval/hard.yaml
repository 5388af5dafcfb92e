# docs/results.md "Hard subset" (paper Table 6): asymmetric objects whose any6d initial pose is far off
# (rotation error > 30 deg or ADD-SB > 0.1 diameter), from the 200-task synthetic set.
tasks: out/tasks/default200
num: 200
hard: true
hard_rot_deg: 30.0
hard_add_rel: 0.1
initializers: [any6d]
seed: 0
env:                  # the env's options (gizmo_gym.env_config.EnvConfig)
  max_turns: 12
  num_views: 1
  image_size: 64
report_image_size: 448
report_samples: 4
workers: 2
