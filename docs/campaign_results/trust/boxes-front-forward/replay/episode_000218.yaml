dynamics: dubins
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: front
scene: ''
scene_up: z
start: [-0.3224502659904465, 0.03868306471671033, -0.408, 0.8410517265316684]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 218
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.46576675212554164, -0.08320924773350451, 0.3398515659561404]
- start: 2.4535708955841464
  command: [0.4123834796257179, 0.12019851151469685, 0.356231264658428]
- start: 4.607656668727403
  command: [0.5000696264136135, -0.07820902744284958, -0.18195618808534492]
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
boxes:
- center: [0.14746963814026098, 1.1836287518152817, -0.2469521817901096]
  size: [0.563647527827197, 0.3237135671180277, 1.1886017857590325]
  yaw: -1.5147321409342884
