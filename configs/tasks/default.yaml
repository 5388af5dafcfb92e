# The env's embedded default (gizmo_gym.tasks.default_config()): small and fast.
name: default
families: [room, clutter]
objects_per_scene: [5, 7]
targets_per_scene: 8
object_names: [002_master_chef_can, 003_cracker_box, 004_sugar_box, 005_tomato_soup_can, 006_mustard_bottle,
  010_potted_meat_can, 011_banana, 013_apple, 019_pitcher_base, 021_bleach_cleanser, 024_bowl, 025_mug,
  035_power_drill, 036_wood_block, 037_scissors, 048_hammer, 061_foam_brick, 065-a_cups, 065-d_cups, 077_rubiks_cube]
num_frames: 10
keep_frames: 4
max_points: 40000
object_samples: 1024
