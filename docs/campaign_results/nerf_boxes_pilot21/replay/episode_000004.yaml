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
start: [-0.9196100194236407, 1.7893461021968613, -0.408, -1.9452849460868973]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 12000040
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.0, 0.0, -1.1887757164243808]
- start: 0.8396408652941442
  command: [0.7071820854561308, 0.0, 0.0]
- start: 2.379412554505389
  command: [0.0, 0.0, -1.5651395137147568]
- start: 3.2403044861343577
  command: [0.5296179250863274, 0.0, 0.0]
- start: 4.751989919885856
  command: [0.0, 0.0, 1.128437153351757]
- start: 5.643777217913704
  command: [0.8892722516490866, 0.0, 0.0]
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
- center: [-2.1404730833722243, 1.7833394119521708, -0.5009991734032262]
  size: [0.700149678623835, 0.5957688931275675, 1.5909298644881296]
  yaw: 2.01709927593347
- center: [-1.8280000000000118, -0.16400000000001036, -0.486590710296568]
  size: [0.6044668938981355, 0.42690931139113064, 1.1565897929127587]
  yaw: 1.9002513557375762
