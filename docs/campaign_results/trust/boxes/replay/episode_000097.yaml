dynamics: double
policy: key-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-1.7548235160460628, -0.6328912847512015, -0.408, -1.4718910749037823]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 97
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [1.0, 0.0, 1.0]
- start: 0.3027525311788815
  command: [0.0, 0.0, 0.0]
- start: 0.6961849187294831
  command: [1.0, 0.0, 0.0]
- start: 2.4981958704712577
  command: [0.0, 0.0, 0.0]
- start: 2.8359254889867866
  command: [1.0, 0.0, 0.0]
- start: 5.2876257906438955
  command: [0.0, 0.0, 0.0]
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
- center: [-1.3514471693708807, -1.6801772079234685, -0.3090960234813048]
  size: [0.20730355097932074, 0.6522254976455302, 1.7405932903163783]
  yaw: -0.16839993309291845
- center: [-1.6280000000000125, 1.2359999999999847, -0.4207735700513189]
  size: [0.4652228079403054, 0.519682699677861, 0.8765251281832569]
  yaw: 2.8549723818132495
- center: [-0.07800000000001805, 1.435999999999984, -0.4889250304109696]
  size: [0.7136530397815981, 0.6713332014747693, 0.6837501742994494]
  yaw: -2.7085448239054335
