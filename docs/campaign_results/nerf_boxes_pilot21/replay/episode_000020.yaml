dynamics: dubins
policy: key-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-0.24545086578177042, 0.3291863034532676, -0.408, 0.8092544937312702]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 12000056
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [1.0, 0.0, 0.0]
- start: 1.6234099144909568
  command: [0.0, 0.0, 0.0]
- start: 2.193995716665622
  command: [0.0, -1.0, 0.0]
- start: 3.329689115590429
  command: [0.0, 0.0, 0.0]
- start: 3.746523253419051
  command: [0.0, -1.0, 0.0]
- start: 5.322605747728983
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
  step_budget_ms: 2000.0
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
- center: [0.4702638935686684, 0.7538221863644703, -0.5554686827737265]
  size: [0.22060578363874833, 0.20385602896708002, 0.9540633193195553]
  yaw: -2.436457638596268
- center: [-2.9780000000000078, 1.3859999999999841, -0.39742357902337533]
  size: [0.7042690989079612, 0.2938380449305703, 1.712591765385]
  yaw: 0.6938328724764853
- center: [-3.9280000000000044, -0.26400000000001, -0.43074230464002783]
  size: [0.3310259081450426, 0.3831623686544044, 1.6700461090717806]
  yaw: 1.380027178369363
