dynamics: dubins
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-0.5425808882789837, 0.7824853408056832, -0.408, -1.559029628686265]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 288
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.7375348681094729, -0.3462961432218511, 0.7990867562264221]
- start: 1.9952259359205535
  command: [-0.6432295817167328, 0.3040552874147489, 0.2524191583919211]
- start: 4.195037561130695
  command: [0.574897119174824, -0.18930462592881808, 0.36900699492158595]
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
- center: [-1.9268498527264994, 1.4104626647639764, -0.4739522607282406]
  size: [0.6664076834936308, 0.5404908329017617, 1.6385616827312328]
  yaw: 1.3645983612212378
- center: [-2.1280000000000108, -1.114000000000007, -0.4053410777137027]
  size: [0.2082030048534672, 0.42340796028641303, 0.8429242641025666]
  yaw: -0.6221607351252065
