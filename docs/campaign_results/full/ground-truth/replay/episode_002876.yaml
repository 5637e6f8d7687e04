dynamics: dubins
policy: key-script
predictor: ground-truth
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: room1
scene_up: z
start: [-3.2443668435821054, 1.189914895597426, -0.408, -2.4627380989113714]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 2876
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [1.0, 0.0, -1.0]
- start: 0.5725411113355459
  command: [0.0, 0.0, 0.0]
- start: 0.6957578300335734
  command: [1.0, 0.0, 0.0]
- start: 3.1622362130502095
  command: [0.0, 0.0, 0.0]
- start: 3.2776285504254794
  command: [1.0, 0.0, 0.0]
- start: 5.212615486113756
  command: [0.0, 0.0, 0.0]
cbf:
  d_c: 0.1
  alpha: 0.5
  beta: 1.0
  batch_size: 10
  max_batches: 5
  candidate_std: 1.0
  line_search_candidates: 5
  max_invalid_fraction: 0.5
  seed: 0
  step_budget_ms: 3600000.0
  robust_reference: true
limits:
  max_speed: 2.0
  max_acceleration: 3.0
  max_yaw_rate: 2.0
depth_noise:
  preset: none
  frame_drop: 0.0
  latency_ms: 0.0
  max_frame_age_s: 0.25
  near_margin_m: 0.05
boxes: []
