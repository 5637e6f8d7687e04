dynamics: single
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
start: [57.90721405400712, -0.8653395812078398, 1.0, -1.2748457939428883]
duration: 20.0
headless: true
realtime_rate: 1.0
seed: 7
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.6868960872243198, -0.21771288412706413, 0.7047743667257733]
- start: 1.9811244819319695
  command: [0.011547916475115846, 0.5378044446558363, 0.004482558358547495]
- start: 3.802201087196334
  command: [-0.01084009647390066, 0.5367692645246342, -0.018287757984338127]
- start: 5.595301631667686
  command: [-0.08657225808264721, -0.6025153688300607, 0.1694166182267024]
- start: 7.6170908466251195
  command: [0.9056545231882043, -0.3709268529556833, -0.12373799109961325]
- start: 8.999639808952882
  command: [-0.5931676745462403, -0.21926649734755174, 0.2968773656998198]
- start: 11.143723703171252
  command: [-0.5220296408087295, 0.4050242111510643, 0.10206323574258858]
- start: 12.196213980074786
  command: [-0.29879297034504504, 0.3816329439811712, 0.492798699539158]
- start: 14.012688691062474
  command: [0.5602738483146676, -0.17211916552371215, -0.07684725400764736]
- start: 15.63637095958759
  command: [0.06613717996866991, 0.3202943929579454, 0.7640104249567046]
- start: 16.747239272192537
  command: [-0.17533772297976327, -0.8157839327046761, -0.6247603463828896]
- start: 18.202648032048003
  command: [-0.09487568765656065, 0.5445465213011821, 0.7683577695993671]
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
