dynamics: single
policy: velocity-script
predictor: nerf
map: /work/maps/region/room1_region_map.pt
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-1.8832521379132419, 0.23230745909804867, -0.408, 3.0969193834915973]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 60
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.3914800994595975, 0.1476466173101914, -0.14315317222918528]
- start: 2.399393566605254
  command: [0.6497450381013404, 0.31590372441465964, 0.16292678371982205]
- start: 4.276243588254659
  command: [0.7893444007679539, 0.3377968675364961, -0.1943816820048908]
- start: 6.012899828397605
  command: [0.670809370566546, -0.01913070582812035, -0.13434404552540785]
- start: 7.351474760712845
  command: [0.9677247571601054, 0.1791456917513961, -0.0737968862173326]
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
