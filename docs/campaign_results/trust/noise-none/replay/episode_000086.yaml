dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-3.3128909290614637, 0.6867095446016683, -0.408, 0.8205711905244621]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 86
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.3615648348279455, 0.13956259745909116, -0.00471314842798487]
- start: 2.003811770517741
  command: [-0.7337681673701498, 0.08476164407674137, -0.20683922882296457]
- start: 3.0337853009549525
  command: [-0.37856609950617254, 0.05434046235370071, -0.34992056440128994]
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
