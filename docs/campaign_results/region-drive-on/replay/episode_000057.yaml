dynamics: dubins
policy: velocity-script
predictor: nerf
map: /work/maps/region/room1_region_map.pt
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-2.5299530073886767, 0.09660607817416594, -0.408, 2.4379354599017065]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 57
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.5993173411941425, 0.20147702111017737, -0.2476788260173744]
- start: 1.1457267544138559
  command: [-0.5363616293946093, 0.25175635558611037, -0.20577930824166757]
- start: 2.9689398882191336
  command: [-0.7921494436268581, 0.12641517037819164, -0.24200351611879256]
- start: 4.021660867748526
  command: [-0.372472403960181, -0.1431322242968026, 0.36372725745980017]
- start: 5.772539805850313
  command: [-0.8927989805202493, 0.30418115325245937, -0.26887203714896424]
- start: 7.563772577144398
  command: [-0.35472418215589246, -0.09187407956653668, -0.38690343234050906]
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
