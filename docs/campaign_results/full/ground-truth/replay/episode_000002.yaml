dynamics: single
policy: velocity-script
predictor: ground-truth
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: room1
scene_up: z
start: [-3.181635127908223, -2.15352193002228, -0.408, 2.4116450592379923]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 2
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.44023258322092235, -0.07514243434881157, 0.12580730573904164]
- start: 1.7692377512567825
  command: [-0.7935481135709824, 0.0011984691458566056, 0.2260156468036464]
- start: 3.5794103458492614
  command: [-0.9039825628685165, -0.1863573023018017, 0.13232773316488555]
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
