# The synthetic comparison of docs/results.md ("Upstream"): room and clutter scenes with YCB objects, a 40-frame
# handheld-like orbit at 160x120 with the project's depth-noise model, the oracle detector (box noise,
# misses, category confusion, false positives), completion assets, 12-turn episodes.
# Every key is a field of upstream.config.RunConfig (documented there).
name: synthetic
scenes: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
seed: 0
synthetic:
  base_seed: 0
  families: [room, clutter]   # scene i is families[i % 2]
  objects_per_scene: [4, 6]
  near_duplicate_prob: 0.3
  num_frames: 40
  width: 160
  height: 120
  hfov_deg: 62.0
  speed_variation: 0.8
  speed_cycles: 2
  dense_factor: 4
  voxel_m: 0.006
  max_points: 30000
detector:
  kind: oracle
  oracle: {seed: 0, center_noise_rel: 0.08, size_noise_rel: 0.1, yaw_noise_deg: 8.0, miss_rate: 0.15,
           false_positives: 0.3, confusion_rate: 0.05, min_pixels: 30}
parse:
  keyframes: geometry       # Eq. 1 at the project's defaults (delta 0.05 m, lambda 0.5, tau 30, threshold 0.5)
  threshold: 0.5
generator: {kind: completion}
bridge: {max_frames: 4}       # views of each node kept in its task
env: {max_turns: 12, num_views: 1, image_size: 64, ortho: false}  # gizmo_gym.env_config.EnvConfig
compose: {snap: false, separate: false, include_supports: true}
metrics: {scene_samples: 20000, object_samples: 2048, scene_fscore_m: 0.1, object_fscore: 0.05}
