# The skill diagnostic (docs/training.md, "A skill from pixels"): a test of the training chain, not a paper
# result. The only error of x0 is a shift of exactly +0.5 or -0.5 of the object's size along its local x (sign
# uniform; initializer "shift"); rotation and size are exact. The one right edit is `translate x = -0.5` or
# `+0.5`, so a policy that ignores its images gets the sign right half the time (mean reward 9/16), and
# stopping at once keeps the start's level (reward 0). In the orthographic view along local z (image right =
# +x) the target's points lie half outside the box, on its left or on its right: a coarse, whole-image cue.
# (A +-45 degree yaw, drawn as a bar leaning left or right, was tried first: the tiny random-init VLM stayed at
# chance for 600 SFT steps; docs/training.md lists the attempts.)
name: skill
families: [room, clutter]
objects_per_scene: [3, 5]
targets_per_scene: 3
near_duplicate_prob: 0.0
object_names: [003_cracker_box, 004_sugar_box, 006_mustard_bottle, 010_potted_meat_can, 011_banana, 025_mug,
  035_power_drill, 048_hammer]
num_frames: 6
width: 160
height: 120
keep_frames: 1
min_visible_px: 40
max_points: 8000
object_samples: 512
initializer: shift
initializer_config:
  shift_rel: 0.5
  shift_axis: x
mismatches: [exact]
mismatch_level: [0.0, 0.0]
