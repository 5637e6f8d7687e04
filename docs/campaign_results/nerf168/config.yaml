# The full suite's NeRF part (nerfcbf_drake/campaign/suites/full.yaml), its first 168
# episodes (2 per cell): a check of the day's SLAM and CBF changes on all four scenes.
scenes: [room1, multiroom, corridor_poles, office]
episodes: 168
predictors: [nerf]
episode_seconds: 5.0
seed: 0
