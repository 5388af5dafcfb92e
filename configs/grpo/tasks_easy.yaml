# Task generation for the "easy" RL variant used by the CPU demo and the learning test: the SAM3D-like
# initializer with a tiny residual, so the initial pose is usually already in the success/excellent band.
# What a policy can still learn there is *when to stop*: stopping at once keeps the top reward (9/8),
# an edit usually costs a level, a large edit or a malformed action scores 0.
name: easy
families: [room, clutter]
objects_per_scene: [5, 7]
targets_per_scene: 8
num_frames: 10
keep_frames: 4
max_points: 40000
object_samples: 1024
initializer: sam3d
initializer_config:
  sam3d_rot_deg: 1.0
  sam3d_trans_rel: 0.005
  sam3d_log_scale: 0.005
