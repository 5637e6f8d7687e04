# The default full campaign: Room1 and the three shipped
# scenes, all three plants, every default family, ground truth and then the NeRF map.
#   python -m diagrams.campaign --suite full --out out/full
# The ground-truth part's settings are those of the campaign already run into
# /work/campaigns/full/ground-truth (its campaign.json), so that directory resumes as this
# part; do not change them without a new --out.
# The NeRF part is the first 600 episodes of the 84 cells' round robin (7 or 8 per cell: the
# first 12 cells get 8), at least 600 NeRF episodes; its maps are built in the
# background while the ground-truth part runs (campaign.suite.BackgroundMaps), so that the
# suite fits 90 minutes on 2 cores with no map cached yet.
description: >-
  The default full campaign: Room1, multiroom, corridor_poles and office; single, double and
  dubins; all 7 nominal families; ground-truth foresight (3024 episodes) and the NeRF map
  (600 episodes); 5 s episodes, seed 0.
parts:
  - name: ground-truth
    description: ground-truth foresight
    scenes: [room1, multiroom, corridor_poles, office]
    episodes: 3024
    predictors: [ground-truth]
    episode_seconds: 5.0
    seed: 0
  - name: nerf
    description: NeRF map foresight (7 or 8 episodes per cell)
    scenes: [room1, multiroom, corridor_poles, office]
    episodes: 600
    predictors: [nerf]
    episode_seconds: 5.0
    seed: 0
