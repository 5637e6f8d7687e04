dynamics: single
policy: forward
predictor: ground-truth
map: ''
scan_radius: 0.0
mapping: inline
map_window: true
map_storage: dense
controller: density-cbf
rig: front
scene: room1
scene_up: z
start: [-2.1085728031900945, 0.18454145064459715, -0.408, 1.5786230124596097]
duration: 10.0
headless: true
realtime_rate: 1.0
seed: 4
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script: []
cbf:
  d_c: -30.0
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
