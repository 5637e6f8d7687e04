"""Evaluation campaigns: many randomized episodes per scene, run on Ray, scored by ground truth.

  * `config`: `CampaignConfig`, what a campaign runs (YAML via `options.load_yaml`).
  * `generator`: reproducible episodes (start poses in the room's connected free space, nominal
    families); episode i depends only on the campaign's settings, its seed and i.
  * `runner`: Ray actors that keep scenes (and maps) warm and run episodes through
    `episode.run_episode`; timeouts, crashes and resume.
  * `results`: the results table (Parquet), its journal, and comparing two runs.
  * `report`: REPORT.md and figures with Clopper-Pearson bounds on the collision probability.
  * `suite`: suites, named lists of campaigns run in turn with one report (shipped: suites/).

See docs/campaigns.md.
"""
