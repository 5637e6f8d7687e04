dynamics: double
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: front
scene: ''
scene_up: z
start: [-0.5439385287248614, -1.7005568973713339, -0.408, -2.133883006727503]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 124
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.6318305817513163, 0.287500928209539, 0.36104249761913854]
- start: 1.2806177028828003
  command: [0.31929456226154374, -0.07090633188152574, -0.06818039636177164]
- start: 3.4420937763301946
  command: [0.4409706468761891, -0.23558633505163257, 0.0030620127124369456]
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
- center: [-0.5098856407695574, -2.4239276472463938, -0.3717469793047139]
  size: [0.4291877556846933, 0.3910037163294168, 1.0899565483897349]
  yaw: 1.225951906238146
- center: [-0.32800000000001717, 0.4359999999999875, -0.5807438306940382]
  size: [0.7974904518138175, 0.41722532025790254, 1.1936210908213378]
  yaw: 2.1090744865501962
- center: [-1.5780000000000127, 1.5859999999999834, -0.5161882839720813]
  size: [0.23376468511591753, 0.32809836719933394, 1.5719644484168662]
  yaw: -0.237799654928883
