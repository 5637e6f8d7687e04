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
start: [-2.9207150051433937, -0.595096520825019, -0.408, -1.046667700920406]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 12000039
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.022156609894672975, -0.3502844836616593, 0.0816490126994403]
- start: 1.9894148648688312
  command: [0.259482439946207, -0.7802435409979123, 0.14296048971843195]
- start: 3.9048502415271145
  command: [0.2894499357331641, -0.8887794413010869, -0.062090741758602075]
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
- center: [-4.073804520153003, -2.3301771529507125, -0.5136857378330317]
  size: [0.6714589992093274, 0.3512211122466141, 1.578647582783336]
  yaw: -2.434421927856178
- center: [-0.07800000000001805, 0.03599999999998893, -0.5418597313773498]
  size: [0.6260371574931208, 0.6750060788796627, 1.388763835794834]
  yaw: 2.947859091605644
