dynamics: double
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-3.0048399496848326, 1.5872962976594733, -0.408, -2.0002610347562504]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 240
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.3567553966982683, -0.06450576193738547, -0.06709539989963104]
- start: 1.772110829884452
  command: [-0.6638816626248177, -0.06568089366125136, 0.3550259937357132]
- start: 3.235705323899073
  command: [-0.7526739845781918, -0.1784046732370592, 0.03752838699975458]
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
- center: [-2.7224159034009783, 2.2437617749971754, -0.6618258797915079]
  size: [0.2510676814937988, 0.23140404985924665, 1.0256005239016044]
  yaw: -3.0923122464790445
- center: [-3.178000000000007, -1.0140000000000073, -0.2165740784897784]
  size: [0.6358648314434177, 0.27295644926552975, 1.6069578826155324]
  yaw: 0.8326854356742852
- center: [-1.478000000000013, 1.0359999999999854, -0.22489604765291096]
  size: [0.7887398590687686, 0.3561115127687834, 1.124333026232037]
  yaw: -1.8402676005359577
