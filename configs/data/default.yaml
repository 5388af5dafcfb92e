# The paper-style SFT set: 448 px observations, all four initializers cycled, DART injection on.
# Scale out with --workers K on one machine or --shard I/N over many (shards merge by concatenation).
num: 2000
seed: 0
env:                      # the env's options (gizmo_gym.env_config.EnvConfig; docs/env.md)
  image_size: 448
  max_turns: 12
  num_views: 1
  aux_views: 0
  ortho: true
initializers: [random, boxer, any6d, sam3d]
inject: true
inject_prob: 0.35
inject_max: 3
history: full
max_image_turns: null
shard_size: 32
image_format: png
workers: 2
