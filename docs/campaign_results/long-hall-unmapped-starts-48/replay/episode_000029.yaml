dynamics: dubins
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: inline
map_window: true
map_storage: dense
controller: visual-cbf
rig: ring4-tall
scene: /work/campaigns/scenes/long_hall/long_hall.obj
scene_up: z
start: [14.70860339821363, -0.737915956829318, 1.0, 3.074860110537701]
duration: 20.0
headless: true
realtime_rate: 1.0
seed: 29
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.6652906023699102, 0.628032895520675, -0.14391256463976598]
- start: 1.9312556211755467
  command: [0.8667152287455482, -0.06283945134632218, -0.5421276737089493]
- start: 4.307325769915898
  command: [0.20655452529886595, 0.38244784390069547, -0.33754198299542626]
- start: 6.2236847871690015
  command: [0.08837133627224371, 0.7083937354148927, 0.763514127670972]
- start: 7.648516550123036
  command: [-0.7569526440834565, -0.30628521061308583, 0.6331127324794568]
- start: 9.204508296833266
  command: [0.22214415582343697, 0.7946208804497984, 0.2948203985809066]
- start: 10.66309830708304
  command: [-0.664805658008709, -0.25197012238575417, -0.11115684702222839]
- start: 11.794339386033341
  command: [-0.422327029004369, -0.08799783901080871, 0.0671777318169825]
- start: 13.761646503669299
  command: [-0.8664134326715508, 0.23387846651490993, -0.7450090475653804]
- start: 16.17597455947267
  command: [-0.789763096095723, -0.44028081627581467, 0.38355702224972]
- start: 18.398421635687594
  command: [-0.5026341685817828, 0.27869643751432177, -0.6143914101925063]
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
