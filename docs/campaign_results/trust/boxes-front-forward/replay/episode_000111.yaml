dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: front
scene: ''
scene_up: z
start: [-1.623515140394163, -0.8050997447017427, -0.408, -2.7699204290952535]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 111
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.46287976408784615, -0.2529049595704137, -0.3574820475953975]
- start: 1.8858979119515165
  command: [0.6119921989721941, 0.3531154339624568, -0.09900991488496008]
- start: 3.41747245313082
  command: [0.503186877231679, -0.06677924309943721, 0.322025206656537]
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
- center: [-2.4282577849253384, -0.48255322443004556, -0.20463427850732144]
  size: [0.5106438062874143, 0.4951259510105125, 1.4053310436910067]
  yaw: 1.6236493039281497
