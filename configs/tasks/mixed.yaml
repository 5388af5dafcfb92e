# Training mixture: rooms with furniture and tabletop layouts + clutter on textured planes, every YCB object
# with a 6-40 cm box, all five mismatch kinds, random initial poses (the paper trains on hard random inits).
name: mixed
families: [room, clutter]
objects_per_scene: [5, 8]
targets_per_scene: 4
near_duplicate_prob: 0.35
num_frames: 16
width: 320
height: 240
hfov_deg: 62.0
keep_frames: 6
min_visible_px: 120
max_points: 100000
voxel_m: 0.006
initializer: random
mismatches: [exact, deform, decimate, completion, instance]
mismatch_level: [0.2, 0.8]
