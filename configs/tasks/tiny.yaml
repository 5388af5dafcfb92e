# CPU smoke tests: a handful of seconds per scene.
name: tiny
families: [room, clutter]
objects_per_scene: [3, 4]
targets_per_scene: 2
object_names: [003_cracker_box, 005_tomato_soup_can, 025_mug, 024_bowl, 061_foam_brick, 006_mustard_bottle]
num_frames: 10
width: 160
height: 120
keep_frames: 2
min_visible_px: 40
max_points: 5000
object_samples: 256
