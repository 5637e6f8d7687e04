dynamics: dubins
policy: velocity-script
predictor: nerf
map: /work/maps/region/room1_region_map.pt
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-2.3443966017863844, 0.22308404317066968, -0.408, 3.074860110537701]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 71
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.6652906023699102, 0.628032895520675, -0.14391256463976598]
- start: 1.9312556211755467
  command: [0.8667152287455482, -0.06283945134632218, -0.5421276737089493]
- start: 4.307325769915898
  command: [0.20655452529886595, 0.38244784390069547, -0.33754198299542626]
- start: 6.2236847871690015
  command: [0.08837133627224371, 0.7083937354148927, 0.763514127670972]
- start: 7.648516550123036
  command: [-0.7569526440834565, -0.30628521061308583, 0.6331127324794568]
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
