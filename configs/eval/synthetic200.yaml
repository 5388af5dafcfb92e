# docs/results.md "Pose refinement (synthetic)": 200 generated tasks (configs/tasks/default.yaml, seeds 0-199),
# every initializer, one view, 12 turns. Generate the tasks first (not committed):
#   python -m gizmo_gym.tasks generate --config configs/tasks/default.yaml --num 200 --out out/tasks/default200 --workers 1
tasks: out/tasks/default200
num: 200
initializers: [random, boxer, any6d, sam3d]
seed: 0
env:                  # the env's options (gizmo_gym.env_config.EnvConfig)
  max_turns: 12
  num_views: 1
  image_size: 64      # noop / random / expert / icp do not look at the images; the report re-renders at 448
report_image_size: 448
report_samples: 6
workers: 2
