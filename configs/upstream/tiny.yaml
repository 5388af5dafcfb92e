# Smoke-test config of `python -m upstream.run` (tests/upstream/test_run.py): one small synthetic scene,
# rendered at 96x72, a handful of frames; a few seconds on a CPU. Every key is a field of
# upstream.config.RunConfig (documented there); keys left out keep their defaults.
name: tiny
scenes: [0]                 # synthetic scene indices for `--capture synthetic`
seed: 0                     # expert seed / env reset seed (object k uses seed + k)
synthetic:                  # upstream.synthetic.SyntheticCaptureConfig
  base_seed: 1
  families: [room]
  object_names: [003_cracker_box, 005_tomato_soup_can, 025_mug, 061_foam_brick]
  objects_per_scene: [2, 3]
  near_duplicate_prob: 0.0  # no twins: keeps the toy scene unambiguous
  num_frames: 10
  width: 96
  height: 72
  speed_variation: 0.8      # handheld-like speed profile (0 = uniform orbit)
  speed_cycles: 2
  min_visible_px: 20        # redraw a layout whose orbit shows no object in some frame
  max_points: 8000
detector:
  kind: auto                # oracle on synthetic captures, geometric on real ones
  oracle: {seed: 0, false_positives: 0.0, min_pixels: 15}
parse:                      # upstream.parse.ParseConfig (Eq. 1 keyframes, grouping, consolidation, relations)
  keyframes: geometry
  min_points: 10
generator: {kind: completion}
bridge: {max_frames: 2}       # views of each node kept in its task
env: {max_turns: 12, num_views: 1, image_size: 32, ortho: false}  # gizmo_gym.env_config.EnvConfig
compose: {snap: false, separate: false, include_supports: true}
metrics: {scene_samples: 4000, object_samples: 512, scene_fscore_m: 0.1, object_fscore: 0.05}
