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
start: [58.29561671178636, -0.7758364552290262, 1.0, -1.204840375915924]
duration: 20.0
headless: true
realtime_rate: 1.0
seed: 13
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.6564015625879547, -0.049225213625797744, -0.6076328677872822]
- start: 1.1621246302794543
  command: [-0.7826746239965217, 0.21824898540524382, 0.5567798341661259]
- start: 3.3060769420731244
  command: [0.3801737118629163, 0.03172493691748086, -0.7623911733122937]
- start: 4.652639904519131
  command: [-0.5150528240365382, -0.3329742933124544, -0.34398793070958666]
- start: 6.46530266018333
  command: [0.7468779016447901, 0.2607939333525936, -0.7987643168445285]
- start: 7.729357688425666
  command: [-0.4723869267662377, -0.7882851777833322, 0.46844050995834774]
- start: 9.97477657882675
  command: [0.2891734876509772, 0.0846212479721994, 0.3382869985222663]
- start: 11.569941420646012
  command: [-0.36133947895999385, -0.4809147037876631, -0.6554169515760613]
- start: 13.210435882503324
  command: [-0.22795933996309525, 0.8074464773983405, 0.4793987518272571]
- start: 15.482570824195594
  command: [0.3210827725668591, -0.7646957938881892, -0.23662255698615675]
- start: 16.66406190439151
  command: [-0.463559138047896, 0.02348683570026753, -0.49839352422789196]
- start: 18.591740091184437
  command: [-0.8001336190630499, -0.18819437790140933, 0.4352944211545846]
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
