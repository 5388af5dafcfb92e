# Task generation for the evaluation tests: one small scene, two targets (seconds on a CPU).
name: evaltiny
families: [room]
objects_per_scene: [3, 3]
targets_per_scene: 2
object_names: [003_cracker_box, 035_power_drill, 025_mug, 061_foam_brick]
num_frames: 10
width: 160
height: 120
keep_frames: 1
min_visible_px: 40
max_points: 4000
object_samples: 256
