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
start: [-0.5059535633008587, 0.511849167115714, -0.408, 2.0107278262722623]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 71
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.6687066344965181, -0.02456668333670888, -0.15691497081273953]
- start: 1.3204184406682764
  command: [0.4286246211669298, -0.10743451302672653, -0.2150315906958248]
- start: 2.3862530510076656
  command: [0.46725954502147854, 0.23326415738436496, 0.04103983850885823]
- start: 4.879378067423662
  command: [0.6933456068887252, 0.13617514321792437, -0.37682854360902723]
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
- center: [-1.0631617772319983, 2.2367768880739614, -0.4156017409209726]
  size: [0.2569235499142116, 0.40098098050742026, 0.8374756868697191]
  yaw: 1.456468240714372
