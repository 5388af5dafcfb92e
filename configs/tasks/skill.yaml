# The skill diagnostic (docs/training.md, "A skill from pixels"): a test of the training chain, not a paper
# result. The only error of x0 is a turn of exactly +45 or -45 degrees (sign uniform) about the asset's local z
# (initializer "yaw"); centre and size are exact. The one right edit is `rotate z = -45` or `+45`, so a policy
# that ignores its images gets the sign right half the time, and stopping at once keeps the start's low level.
# Objects: flat, elongated YCB objects (z is their thin axis, x/y extents differ by >= 1.5x), so the view
# along local z shows the object as a bar turned left or right inside the axis-aligned box.
name: skill
families: [room, clutter]
objects_per_scene: [3, 5]
targets_per_scene: 3
near_duplicate_prob: 0.0
object_names: [011_banana, 030_fork, 031_spoon, 032_knife, 033_spatula, 037_scissors, 042_adjustable_wrench,
  043_phillips_screwdriver, 048_hammer, 051_large_clamp, 072-b_toy_airplane, 073-g_lego_duplo]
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
