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
start: [-1.4445042177300387, 2.067077699932191, -0.408, 2.7493833113548414]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 12000038
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.9406003497224459, 0.15219999757838157, -0.08436416379377276]
- start: 1.1506271441491882
  command: [-0.8335838335129515, -0.0344122041958089, -0.38747504229669644]
- start: 3.629338695903476
  command: [-0.5694996976193345, -0.1657724910447392, -0.3499519340561791]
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
- center: [-0.20385450226820256, 1.195279548761531, -0.33042811184542487]
  size: [0.33026768579111976, 0.33277552899098417, 1.2147096752321973]
  yaw: -0.39857921661334705
- center: [-1.3780000000000134, 0.9859999999999856, -0.2001978082830587]
  size: [0.695153101078173, 0.21671223589563648, 1.3621297786125686]
  yaw: -2.65489027803466
- center: [-1.7280000000000122, -0.814000000000008, -0.7397256973935186]
  size: [0.24255107575437945, 0.4724499928441629, 1.0823048425497628]
  yaw: 1.4904213236797368
