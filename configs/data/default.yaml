# The paper-style SFT set: the closed-loop setting of GRPO (configs/grpo/qwen2_5_vl_3b.yaml: 4 views + the
# orthographic views, 336 px, full history, 12 turns; one layout from data to RL), all four initializers
# cycled, DART injection on.
# Scale out with --workers K on one machine or --shard I/N over many (shards merge by concatenation).
num: 2000
seed: 0
env:                      # the env's options (gizmo_gym.env_config.EnvConfig; docs/env.md)
  image_size: 336
  max_turns: 12
  num_views: 4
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
