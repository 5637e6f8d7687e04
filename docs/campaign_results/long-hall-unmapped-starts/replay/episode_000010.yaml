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
start: [23.683924357881853, 0.4103560833974915, 1.0, -1.1937050208544722]
duration: 20.0
headless: true
realtime_rate: 1.0
seed: 10
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.49381884344876953, -0.14771214395320764, -0.3327291153043212]
- start: 1.518477911116187
  command: [0.46927376991403186, -0.18836852552559838, 0.11288376648313603]
- start: 3.282776844858653
  command: [0.5394254520780621, -0.14363977177811021, -0.35323725135892686]
- start: 4.348943575095659
  command: [0.5782809888290005, -0.04775398368732723, 0.23531329599283868]
- start: 5.598405063473479
  command: [0.8344909000504283, 0.15874866156454362, -0.22585466529638173]
- start: 7.974613348796143
  command: [0.6942082962586911, -0.1933371621625354, 0.26875717192115534]
- start: 9.55029358226128
  command: [0.41494993741692704, 0.06913869519878063, -0.22723645645077958]
- start: 11.714705636017673
  command: [0.5521565713115856, -0.3098484287246968, -0.15563385062417057]
- start: 14.200699515975765
  command: [0.6850784626670551, 0.31291510962616725, 0.2023550251030133]
- start: 16.081625863771794
  command: [0.7778357927907328, -0.0003593009616286967, 0.2773006597511173]
- start: 17.373016874599173
  command: [0.4646187752055779, 0.20634308394290093, -0.043533116104500114]
- start: 18.417324627153178
  command: [0.4127443177019706, -0.04182301982897741, -0.24807292462522623]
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
