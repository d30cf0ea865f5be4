# Packaged quality settings. Your own file (villax quality --config my.yaml) is read after this one
# and needs only what it changes; precedence and every setting: pipeline/quality/config.py.
#   analysis:   how frames are decoded and measured (changing it re-decodes the videos)
#   thresholds: how the measurements are judged (changing only these re-decides in seconds)
# Units: blur = variance of the Laplacian of the luma at the analysis size (short side 128 px);
# luma 0-255; shake and global motion in % of the frame's short side per frame; times in seconds.
version: 1
defaults:
  analysis:
    short_side: 128
    motion_short_side: 64
    motion_every: 2
    blur_every: 2
    cut_short_side: 64
    cut_detector: adaptive
    cut_threshold: 27.0
    cut_adaptive_threshold: 3.0
    cut_min_scene_s: 0.5
    cut_every: 1
    hash_frames: 16
    dark_level: 20
    bright_level: 245
    change_level: 12
  thresholds:
    blur_min: 15.0
    blur_rel_min: 0.25
    contrast_min: 5.0
    dark_pixel_fraction: 0.9
    overexposed_pixel_fraction: 0.5
    max_dark_fraction: 0.5
    max_overexposed_fraction: 0.5
    shake_max: 5.0
    max_static_fraction: 0.9
    min_width: 64
    min_height: 64
    aspect_min: 0.33
    aspect_max: 3.0
    duplicate_hamming: 6.0
    duplicate_length_tol: 0.1
    lowdim_nonfinite_max: 0
    min_transitions: 1            # at the registry's stride K: an episode needs K + 1 steps to label anything
    lowdim_range_k: 10.0
    lowdim_out_of_range_max: 0
    static_diff_max: 1.0
    static_changed_max: 0.005
    static_min_s: 1.0
    min_segment_s: 1.0
    min_segment_steps: 2
kinds:
  robot:
    analysis:
      detect_cuts: false          # fixed and wrist cameras: cuts are lighting changes, not edits
    thresholds:
      split_at_cuts: false
      static_diff_max: 2.0        # frozen frames AND action ~0 (both required), so a looser pixel test
      static_min_s: 0.5           # the paper trims static, zero-action frames from robot data
      static_require_action: true
      static_action_rel: 0.05
      static_action_mode: either
      gripper_dim: -1
      min_duration_s: 0.5
      min_segment_s: 0.5
      min_segment_steps: 4
      shake_max: 12.0             # fixed or arm-mounted cameras: global motion is mostly the robot's own
  human:
    analysis:
      detect_cuts: true
    thresholds:
      split_at_cuts: true
      static_diff_max: 1.0
      static_min_s: 1.0
      min_duration_s: 1.0
      min_segment_s: 1.0
      min_segment_steps: 8
      min_width: 128
      min_height: 112
datasets:
  # the bundled demo data (villax demo / dags/quickstart.yaml) is generated: flat-shaded 64x64 frames
  demo_rlds:
    thresholds: {blur_min: null}   # no texture: absolute sharpness means nothing (relative blur still applies)
  demo_ego:
    thresholds: {min_width: 64, min_height: 64}
