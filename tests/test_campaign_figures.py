"""The campaign report's clearance figure: small multiples a person can read at 100 % zoom."""

import matplotlib.image
import numpy as np

from nerfcbf_drake.campaign.config import FAMILIES
from nerfcbf_drake.campaign.report import FIGURE_DPI, _figures, clearance_figure


def cell(clearance, collisions=0):
    return {"episodes": len(clearance), "collisions": collisions, "clearance": list(clearance)}


def synthetic_summary():
    """Two scenes x two predictors x two plants x three families, given out of report order;
    every clearance value distinct, so each panel's points can be told apart."""
    rng = np.random.default_rng(0)
    summary = {}
    for scene in ("office", "room1"):
        for predictor in ("nerf", "ground-truth"):
            for plant in ("double", "single"):
                for family in ("teleop", "forward", "any"):
                    n = int(rng.integers(1, 6))
                    values = rng.uniform(-0.05, 0.9, n)
                    summary[(scene, plant, predictor, family)] = cell(
                        values, int(np.sum(values < 0))
                    )
    summary[("office", "single", "nerf", "strafe")] = cell([])  # no episode: no column
    return summary


def panel_points(ax):
    return np.sort(np.concatenate([c.get_offsets()[:, 1] for c in ax.collections]))


def test_one_panel_per_scene_and_predictor_with_each_episode_in_it():
    summary = synthetic_summary()
    fig = clearance_figure(summary)
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 4
    for ax in panels:
        title = ax.get_title()
        scene, predictor = title.split(":")[0].split(", ")
        cells = [s for k, s in summary.items() if (k[0], k[2]) == (scene, predictor)]
        episodes = sum(s["episodes"] for s in cells)
        collided = sum(s["collisions"] for s in cells)
        assert title == f"{scene}, {predictor}: {episodes} episodes, {collided} collided"
        np.testing.assert_allclose(
            panel_points(ax), np.sort(np.concatenate([s["clearance"] for s in cells]))
        )
        # Families in report order (the campaign's default order), not in order of appearance.
        assert [t.get_text() for t in ax.get_xticklabels()] == ["forward", "any", "teleop"]
    # Plants get the legend in their usual order, single first.
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["single", "double", "contact (clearance 0)"]


def test_the_full_campaigns_figure_fits_1600_pixels_with_no_text_under_9_points(tmp_path):
    """4 scenes x 3 plants x 7 families, the default full campaign's part: the old one-strip
    figure was 4378 px wide with 7-point labels."""
    rng = np.random.default_rng(1)
    summary = {
        (scene, plant, "ground-truth", family): cell(rng.uniform(0.05, 0.9, 36))
        for scene in ("room1", "multiroom", "corridor_poles", "office")
        for plant in ("single", "double", "dubins")
        for family in FAMILIES
    }
    fig = clearance_figure(summary)
    width_px, height_px = fig.get_size_inches() * FIGURE_DPI
    assert width_px <= 1600 and height_px <= 1000
    assert len([ax for ax in fig.axes if ax.get_visible()]) == 4
    texts = [t for t in fig.findobj(lambda o: hasattr(o, "get_fontsize")) if t.get_text()]
    assert texts and min(t.get_fontsize() for t in texts) >= 9
    # The saved file is what was measured.

    assert _figures([], summary, tmp_path)[0] == "min_clearance.png"
    image = matplotlib.image.imread(tmp_path / "min_clearance.png")
    assert image.shape[1] == round(width_px) and image.shape[0] == round(height_px)


def test_many_plants_and_families_stay_within_the_width_and_nothing_gives_no_figure():
    summary = {
        ("room1", plant, "nerf", family): cell([0.1, 0.2, 0.3])
        for plant in ("single", "double", "dubins", "p4", "p5")
        for family in FAMILIES + ("paper",)
    }
    summary[("office", "single", "nerf", "forward")] = cell([0.4])
    fig = clearance_figure(summary)
    assert fig.get_size_inches()[0] * FIGURE_DPI <= 1600
    assert clearance_figure({("room1", "single", "nerf", "forward"): cell([])}) is None
