# The skill diagnostic (docs/training.md, "A skill from pixels"): a test of the training chain, not a paper
# result. The only error of x0 is a turn of exactly +45 or -45 degrees (sign uniform) about the asset's local z
# (initializer "yaw"); centre and size are exact. The one right edit is `rotate z = -45` or `+45`, so a policy
# that ignores its images gets the sign right half the time, and stopping at once keeps the start's low level.
# Objects: thin YCB objects whose canonical footprint (x-y extents) is over twice as long along y as along x, so
# the view along local z (image up = +y) shows the object's points as a bar leaning inside a tall box: "/" when
# the start is turned by +45 (answer: rotate z = -45), "\" when by -45 (answer: +45). Objects long along x would
# flip that rule with the box's shape, an XOR that a tiny model learns far more slowly.
name: skill
families: [room, clutter]
objects_per_scene: [3, 5]
targets_per_scene: 3
near_duplicate_prob: 0.0
object_names: [011_banana, 037_scissors, 040_large_marker, 042_adjustable_wrench, 048_hammer]
num_frames: 6
width: 160
height: 120
keep_frames: 1
min_visible_px: 40
max_points: 8000
object_samples: 512
initializer: yaw
initializer_config:
  yaw_deg: 45.0
  yaw_axis: z
mismatches: [exact]
mismatch_level: [0.0, 0.0]
