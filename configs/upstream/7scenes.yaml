# The loop on the real 7-Scenes sequence (../shared/realdata/7scenes): no ground truth, so the geometric
# detector (clusters above support planes), `--policy noop` only, no scores; the graph and the composed
# scene are written. Every key is a field of upstream.config.RunConfig (documented there).
name: 7scenes
real:
  step: 2                   # every 2nd of the 334 frames
  max_frames: null
  downsample: 4             # 120x160 depth and colour
  up: null                  # read gravity-direction.txt (up = -gravity)
  voxel_m: 0.01
  max_points: 60000
detector:
  kind: geometric
  geometric: {plane_tol_m: 0.02, voxel_m: 0.03, min_points: 30, min_size_m: 0.08, max_size_m: 0.6}
parse:
  keyframes: geometry
  min_points: 15
generator: {kind: completion}
bridge: {max_frames: 4}       # views of each node kept in its task
env: {max_turns: 12, num_views: 1, image_size: 64, ortho: false}  # gizmo_gym.env_config.EnvConfig
