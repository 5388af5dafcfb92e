# Indoor rooms only (table / shelf / cabinet with tabletop arrangements), Boxer-like initial boxes.
name: room
families: [room]
objects_per_scene: [5, 8]
targets_per_scene: 4
num_frames: 20
keep_frames: 8
initializer: boxer
