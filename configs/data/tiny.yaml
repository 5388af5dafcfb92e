# A few small conversations for tests and the CPU demo (small images, all four initializers).
num: 8
seed: 0
env:
  image_size: 112
  max_turns: 12
  num_views: 1
  ortho: true
inject: true
inject_prob: 0.35
inject_max: 3
history: full
shard_size: 4
image_format: png
workers: 1
