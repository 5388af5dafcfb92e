# Clutter on textured planes: arbitrary orientations, dense packing, random lighting, retextured assets.
name: clutter
families: [clutter]
objects_per_scene: [7, 10]
targets_per_scene: 5
near_duplicate_prob: 0.5
num_frames: 16
keep_frames: 6
initializer: random
