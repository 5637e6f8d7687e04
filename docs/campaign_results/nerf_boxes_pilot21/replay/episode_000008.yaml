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
start: [-1.9426241668897868, -2.1629729693490614, -0.408, -0.9802415429720863]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 12000044
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.17630818065410786, -0.36925188355888716, 0.36350724188051897]
- start: 2.1380494996377877
  command: [-0.20012244040073468, -0.9769479269728741, 0.44376845574764245]
- start: 3.2650005903481225
  command: [-0.23616739496312414, 0.38051128246359883, -0.0030311954887402015]
- start: 4.677901975339839
  command: [-0.7976680510978665, -0.2721080682108963, -0.21512113126063748]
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
- center: [-1.778000000000012, 0.9859999999999856, -0.2410517169342272]
  size: [0.7271265300911565, 0.6069055067665968, 1.0147638876975238]
  yaw: -0.45351426836279174
- center: [-0.028000000000018233, 1.9359999999999822, -0.4681140798539762]
  size: [0.7498568433544612, 0.7375483586923741, 0.549211184082426]
  yaw: 2.0992119543017056
