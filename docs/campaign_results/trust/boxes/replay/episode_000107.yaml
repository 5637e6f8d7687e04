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
start: [-0.3284517301675534, -0.8127966487818874, -0.408, -1.6787302025196784]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 107
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.39128945994486564, -0.14271959118761451, -0.15779551803070238]
- start: 1.7915980452436457
  command: [-0.8040434389549259, 0.3827504167337681, -0.3185512669612049]
- start: 3.013349089761445
  command: [-0.7518246941802633, -0.4094515283855119, 0.18371647989353446]
- start: 4.277162914881455
  command: [-0.7420724276953449, -0.20735612664837966, -0.2688666853576578]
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
- center: [-0.2062132505352233, 0.10867334759879882, -0.5163690283850519]
  size: [0.358731021330417, 0.21372974678320136, 0.8741219765155002]
  yaw: 2.7483537315695488
- center: [-1.7280000000000122, 1.3359999999999843, -0.5779146570588529]
  size: [0.662137872460473, 0.37381615697687365, 1.3512559766158843]
  yaw: 1.764128200120327
