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
start: [-1.1982823506480662, -1.7691654473775753, -0.408, -0.6804804086386134]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 275
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.7237454024549517, -0.07047498759805322, -0.3273923058736668]
- start: 2.1208551682266386
  command: [-0.4276821871631024, -0.18533346612647653, -0.2652050240499323]
- start: 4.057019822206167
  command: [-0.40357072289788953, 0.13414844357608058, 0.0841229254331819]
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
- center: [-2.3937524441285225, 0.23498486175850433, -0.23610116785366955]
  size: [0.3221658285483779, 0.2985437808536698, 1.04644539148412]
  yaw: 2.7459723639578906
- center: [-3.228000000000007, -1.7640000000000047, -0.37122839795244744]
  size: [0.3578327829743312, 0.33618527891661726, 1.4879817498870291]
  yaw: 2.1710366870789306
- center: [-2.2280000000000104, 1.985999999999982, -0.21122586723889078]
  size: [0.3608965833632136, 0.44924525757874845, 1.0243261986097698]
  yaw: 1.502792724983915
