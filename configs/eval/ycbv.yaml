# docs/results.md "Pose refinement (YCB-Video, real)": the real frames in ../shared/realdata/ycbv, every initializer.
real: ycbv
initializers: [random, boxer, any6d, sam3d]
seed: 0
env:                  # the env's options (gizmo_gym.env_config.EnvConfig)
  max_turns: 12
  num_views: 1
  image_size: 64
report_image_size: 448
report_samples: 4
workers: 1
