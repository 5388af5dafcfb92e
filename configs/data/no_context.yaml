# The paper's "SFT, no context" ablation: every turn is its own example (current observation only),
# labelled with the full remaining correction or stop.
num: 2000
seed: 0
env:
  image_size: 448
inject: true
history: none
shard_size: 32
workers: 2
