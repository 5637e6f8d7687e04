# Trust under real conditions: the NeRF map's foresight
# in a world that changed since mapping, and with a real depth sensor's noise.
#   python -m diagrams.campaign --suite trust --out out/trust
# Every part: Room1, the shipped map, live tracking, mapping off (the map stays as it was
# built: where the world changed it stays stale for the whole episode, the hardest case for
# the observation-consistent foresight), 5 s episodes, seed 0. The two noise parts are the
# same episodes (same seed and cells), so the report compares their intervention pairwise.
description: >-
  Trust under real conditions: Room1 with the NeRF map (mapping off): 1-3 boxes put down after
  mapping (all plants and families; and the front camera alone, forward family), and the
  D435 depth-sensor model against Drake's perfect depth on the same episodes.
parts:
  - name: boxes
    description: 1-3 boxes after mapping, rig ring4-tall, all families
    predictors: [nerf]
    boxes: [1, 3]
    episodes: 315
    episode_seconds: 5.0
    seed: 0
    run: {mapping: 'off'}
  - name: boxes-front-forward
    description: 1-3 boxes after mapping, front camera only, forward family
    predictors: [nerf]
    families: [forward]
    boxes: [1, 3]
    episodes: 300
    episode_seconds: 5.0
    seed: 0
    run: {mapping: 'off', rig: front}
  - name: d435
    description: D435 depth-sensor model on the CBF and SLAM cameras
    predictors: [nerf]
    episodes: 315
    episode_seconds: 5.0
    seed: 0
    compare_with: noise-none
    run: {mapping: 'off', depth_noise: {preset: d435}}
  - name: noise-none
    description: the same episodes with Drake's perfect depth (the noise parts' comparison)
    predictors: [nerf]
    episodes: 315
    episode_seconds: 5.0
    seed: 0
    run: {mapping: 'off'}
