# Object trajectories and agent masks (python -m data.trajectories --config configs/trajectories.yaml).
# Model entries are hub ids or local directories (from_pretrained); on a machine without the hub,
# point them at downloaded copies: detection.model=/models/grounding-dino-base ...
detection:
  model: IDEA-Research/grounding-dino-base
  agent_text: "hand. robot gripper."
  box_threshold: 0.3
  text_threshold: 0.25
  max_agents: 2
  search_frames: 4
tracking:
  model: facebook/sam2.1-hiera-large
  mask_threshold: 0.0
depth:
  model: depth-anything/Depth-Anything-V2-Large-hf   # relative (disparity); made metric from the wrists
  batch_size: 8
  align: true
  ema: 0.5
camera:
  intrinsics: null        # PH2D has none: set the 3x3 K of the stored frames to process it
  anchor_offset_m: 0.01
  min_anchors: 3
  fit_shift: true
lift:
  erode_px: 2
  max_points: 3000
icp:
  trim_fraction: 0.5
  overlap_lambda: 2.0
  point_to_plane: false
quality:
  min_points: 50
  max_rms_m: 0.008
  min_inlier_fraction: 0.5
  min_good_fraction: 0.8
agent:
  dilate_px: 8
run:
  device: auto
  dtype: float32
