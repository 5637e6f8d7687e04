dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: corridor_poles
scene_up: z
start: [17.506464661502918, 0.6689806822066553, 1.0, 2.3385195595524824]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 128
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.3651217356651689, -0.16626600262327804, -0.14973466884840203]
- start: 1.7179240175002137
  command: [-0.856644219272094, 0.18018715611437586, 0.0522267866151605]
- start: 2.738317014211532
  command: [-0.752933571946648, 0.385893261125221, 0.25838103999802986]
- start: 4.771423317208044
  command: [-0.5290535038267572, -0.26069293918036657, -0.19067334430529687]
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
