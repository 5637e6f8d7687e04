"""The report's figures and the video, from `runner.RunResult`s (matplotlib, Agg; OpenCV).

* `plot_time_series`: h, intervention, speed and true distance over time, mean and range
  over runs (Fig. 4, 5);
* `render_frames`, `plot_render_strip`, `write_video`: ground-truth renders at the logged
  poses with the CBF bar (`draw_cbf_bar`, Fig. 3);
* `plot_sweeps` (Fig. 6), `plot_density_cbf` and `plot_density_slices` (Fig. 7).
"""

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, List, Optional, Tuple

import numpy as np

from nerfcbf_drake.baselines.density import DENSITY_BETA
from nerfcbf_drake.outputs import PathLike

if TYPE_CHECKING:
    from nerfcbf_drake.experiments.runs import RunResult
    from nerfcbf_drake.scenes.scene import Scene

# {predictor: its runs} of one setting.
Groups = Mapping[str, Sequence["RunResult"]]
# One render-strip frame: (t, depth, rgb, h, intervened).
Frame = Tuple[float, np.ndarray, np.ndarray, float, bool]
# One density slice: (title, xs, ys, sigma (len(xs), len(ys))).
Slice = Tuple[str, np.ndarray, np.ndarray, np.ndarray]

STRIP_PERIOD_S = 0.5  # seconds between render-strip frames (Fig. 3).
BAR_RANGE = 2.5  # the CBF bar spans h in [-BAR_RANGE, BAR_RANGE], centre h = 0.


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "font.size": 9,
            "axes.titlesize": 10,
            "axes.labelsize": 9,
            "legend.fontsize": 8,
            "figure.dpi": 150,
            "axes.grid": True,
            "grid.alpha": 0.3,
        }
    )
    return plt


COLORS = {"ours": "#1f77b4", "ground-truth": "#2ca02c", "cbf": "#7f7f7f"}


def _series(results, column):
    """Stacked (runs, steps) array of a column (rows truncated to the shortest run)."""
    if column == "speed":
        arrays = [np.hypot(r.table["vx"], r.table["vy"]) for r in results]
    else:
        arrays = [np.asarray(r.table[column], float) for r in results]
    n = min(len(a) for a in arrays)
    return np.asarray(results[0].table["t"][:n]), np.stack([a[:n] for a in arrays])


def _band(ax, t, data, color, label, ls="-"):
    mean = np.nanmean(data, axis=0)
    ax.plot(t, mean, color=color, lw=1.5, ls=ls, label=label)
    if data.shape[0] > 1:
        ax.fill_between(
            t, np.nanmin(data, axis=0), np.nanmax(data, axis=0), color=color, alpha=0.25, lw=0
        )


PANELS = {
    "h": ("CBF value h", "h (m)"),
    "intervention": ("Intervention ||u - u0||", "||u - u0||"),
    "speed": ("Speed", "speed (m/s)"),
    "true_min_depth": ("True min depth (ground truth)", "distance (m)"),
}


def plot_time_series(
    path: PathLike,
    title: str,
    groups: Groups,
    columns: Sequence[str],
    hlines: Optional[Mapping[str, Sequence[Tuple[float, str]]]] = None,
    reference: Optional[Tuple[str, Groups]] = None,
    predictor_labels: Optional[Mapping[str, str]] = None,
    h_label: Optional[Tuple[str, str]] = None,
    command_unit: str = "m/s",
) -> None:
    """Mean and min-max range over runs of each column, one panel per column.

    Args:
        groups: {predictor: [RunResult]}.
        reference: optional (label, {predictor: [RunResult]}) drawn dashed grey (e.g. the CBF).
        hlines: {column: [(y, label)]} horizontal guides.
    """
    plt = _plt()
    fig, axes = plt.subplots(len(columns), 1, figsize=(6.4, 1.9 * len(columns)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, column in zip(axes, columns):
        name, unit = PANELS[column]
        if column == "h" and h_label:
            name, unit = h_label
        if column == "intervention":
            unit = f"{unit} ({command_unit})"
        for predictor, results in groups.items():
            if not results:
                continue
            color = COLORS["ground-truth"] if predictor == "ground-truth" else COLORS["ours"]
            label = (predictor_labels or {}).get(predictor, predictor)
            t, data = _series(results, column)
            runs = f"mean and range of {len(results)} runs" if len(results) > 1 else "1 run"
            # The reference dashed, so that it stays visible where the curves coincide.
            _band(
                ax,
                t,
                data,
                color,
                f"{label} ({runs})",
                ls="--" if predictor == "ground-truth" and len(groups) > 1 else "-",
            )
            if column == "true_min_depth":
                t, clr = _series(results, "true_clearance")
                ax.plot(
                    t,
                    np.nanmean(clr, axis=0),
                    color=color,
                    lw=1.0,
                    ls=":",
                    label=f"{label}: true body clearance (mean)",
                )
        if reference is not None:
            ref_label, ref_groups = reference
            results = next(iter(ref_groups.values()))
            t, data = _series(results, column)
            ax.plot(
                t, np.nanmean(data, axis=0), color=COLORS["cbf"], lw=1.0, ls="--", label=ref_label
            )
        for y, label in (hlines or {}).get(column, []):
            ax.axhline(y, color="k", lw=0.8, ls="-.", alpha=0.6, label=label)
        if column == "true_min_depth":
            # A robot that went through a wall sees nothing (10 m far range): keep the scale.
            ax.set_ylim(-0.15, min(ax.get_ylim()[1], 2.6))
        if column == "h":
            ax.set_ylim(max(ax.get_ylim()[0], -2.6), ax.get_ylim()[1])
        ax.set_title(name, loc="left")
        ax.set_ylabel(unit)
        ax.legend(loc="best", framealpha=0.8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _depth_to_grey(depth, far=3.0):
    d = np.where(np.isfinite(depth), depth, far)
    g = np.clip(d / far, 0.0, 1.0)
    return (255 * g).astype(np.uint8)


def draw_cbf_bar(
    image: np.ndarray, h: float, intervened: bool, width: Optional[int] = None
) -> np.ndarray:
    """Appends the CBF bar to an RGB uint8 image (Fig. 3): blue = passes, red = intervenes.

    The bar spans h in [-BAR_RANGE, BAR_RANGE] bottom to top, its centre line is h = 0, and it
    is filled from the bottom up to the current h.
    """
    import cv2

    height = image.shape[0]
    width = width or max(8, image.shape[1] // 16)
    bar = np.full((height, width, 3), 235, np.uint8)
    frac = (
        (np.clip(h, -BAR_RANGE, BAR_RANGE) + BAR_RANGE) / (2 * BAR_RANGE) if np.isfinite(h) else 1.0
    )
    top = int(round(height * (1.0 - frac)))
    color = (220, 40, 40) if intervened else (40, 90, 220)
    bar[top:, 2:-2] = color
    cv2.line(bar, (0, height // 2), (width - 1, height // 2), (0, 0, 0), 1)
    cv2.rectangle(bar, (0, 0), (width - 1, height - 1), (60, 60, 60), 1)
    return np.concatenate([image, bar], axis=1)


def render_frames(
    scene: "Scene", table: Mapping[str, np.ndarray], every_s: Optional[float] = None
) -> List[Frame]:
    """Ground-truth depth and colour at logged poses: list of (t, depth, rgb, h, intervened)."""
    from nerfcbf_drake.sensing.camera import display_camera_config, planar_poses_to_X_WC
    from nerfcbf_drake.sensing.drake_render import SceneRenderer

    renderer = SceneRenderer(scene, display_camera_config())
    t = table["t"]
    if every_s is None:
        idx = np.arange(len(t))
    else:
        marks = np.arange(0.0, t[-1] + 1e-9, every_s)
        idx = np.unique([int(np.argmin(np.abs(t - m))) for m in marks])
    poses = np.stack([table["x"][idx], table["y"][idx], table["z"][idx], table["yaw"][idx]], 1)
    X_WC = planar_poses_to_X_WC(poses)
    depth = renderer.render_depth(X_WC)
    rgb = renderer.render_color(X_WC)
    return [
        (float(t[i]), depth[k], rgb[k], float(table["h"][i]), bool(table["intervened"][i] > 0.5))
        for k, i in enumerate(idx)
    ]


def _frame_image(depth, rgb, h, intervened):
    grey = _depth_to_grey(depth)
    return np.concatenate(
        [
            draw_cbf_bar(np.repeat(grey[:, :, None], 3, axis=2), h, intervened),
            np.full((grey.shape[0], 4, 3), 255, np.uint8),
            draw_cbf_bar(rgb, h, intervened),
        ],
        axis=1,
    )


def until_stopped(
    frames: List[Frame], table: Mapping[str, np.ndarray], still_m: float = 1e-3
) -> Tuple[List[Frame], Optional[float]]:
    """Drops the strip's frames after the robot stopped for good (they all look the same).

    Returns (frames, time of the first dropped frame or None).
    """
    t = table["t"]
    xy = np.stack([table["x"], table["y"]], axis=1)
    moved = np.linalg.norm(np.diff(xy, axis=0), axis=1) > still_m
    last_move = t[np.flatnonzero(moved)[-1] + 1] if np.any(moved) else t[0]
    keep = [f for f in frames if f[0] <= last_move + STRIP_PERIOD_S + 1e-9]
    if len(keep) == len(frames):
        return frames, None
    return keep, frames[len(keep)][0]


def plot_render_strip(path: PathLike, frames: Sequence[Frame], title: str) -> None:
    """Fig. 3: the frames in rows of four, each titled with its t and h."""
    plt = _plt()
    cols = 4
    rows = int(math.ceil(len(frames) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.9 * cols, 0.95 * rows + 0.6))
    axes = np.atleast_2d(axes)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (t, depth, rgb, h, intervened) in zip(axes.ravel(), frames):
        ax.imshow(_frame_image(depth, rgb, h, intervened))
        ax.set_title(
            f"t = {t:.1f} s, h = {h:+.2f} m" + (" (intervening)" if intervened else ""),
            fontsize=7,
            color="#c0392b" if intervened else "#1f4e9c",
        )
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_video(path: PathLike, frames: Sequence[Frame], fps: int = 10) -> Path:
    """Writes frames (as `render_frames`) to an mp4 (mp4v), or an avi (MJPG) if mp4 fails."""
    import cv2

    images = []
    for t, depth, rgb, h, intervened in frames:
        img = _frame_image(depth, rgb, h, intervened)
        img = np.ascontiguousarray(img[:, :, ::-1])  # BGR for OpenCV.
        label = f"t={t:4.1f}s  h={h:+.2f}m  " + ("INTERVENING" if intervened else "passing")
        cv2.putText(
            img,
            label,
            (6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (0, 0, 255) if intervened else (255, 80, 0),
            1,
            cv2.LINE_AA,
        )
        images.append(img)
    height, width = images[0].shape[:2]
    width -= width % 2
    height -= height % 2
    for suffix, fourcc in ((".mp4", "mp4v"), (".avi", "MJPG")):
        target = Path(path).with_suffix(suffix)
        writer = cv2.VideoWriter(str(target), cv2.VideoWriter.fourcc(*fourcc), fps, (width, height))
        if not writer.isOpened():
            continue
        for img in images:
            writer.write(img[:height, :width])
        writer.release()
        if target.is_file() and target.stat().st_size > 0:
            return target
    raise RuntimeError(f"OpenCV could not write a video to {path} (.mp4 or .avi)")


def plot_sweeps(
    path: PathLike, dc_rows: Sequence[Mapping[str, Any]], alpha_rows: Sequence[Mapping[str, Any]]
) -> None:
    """Fig. 6: mean and max intervention and min true depth per setting (mean, range bars)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.2))
    for ax, rows, name, fixed in (
        (axes[0], dc_rows, "d_c", "α = 0.5"),
        (axes[1], alpha_rows, "α", "d_c = 0.1 m"),
    ):
        labels = [f"{name}={r['value']:g}" for r in rows]
        x = np.arange(len(rows))
        width = 0.26
        for j, (metric, label, color) in enumerate(
            (
                ("mean_intervention", "mean intervention", "#1f77b4"),
                ("max_intervention", "max intervention", "#ff7f0e"),
                ("min_true_depth_m", "min true depth (m)", "#2ca02c"),
            )
        ):
            s = [r[metric] for r in rows]
            mean = np.array([v["mean"] for v in s])
            err = np.array([[v["mean"] - v["min"] for v in s], [v["max"] - v["mean"] for v in s]])
            ax.bar(x + (j - 1) * width, mean, width, yerr=err, capsize=2, color=color, label=label)
        if name == "d_c":
            for xi, r in zip(x, rows):
                ax.plot([xi + 0.5 * width, xi + 1.5 * width], [r["value"]] * 2, "k-", lw=1.2)
            ax.plot([], [], "k-", lw=1.2, label="d_c (target min depth)")
        ax.set_xticks(x)
        ax.set_xticklabels(labels)
        ax.set_ylabel("m/s (intervention), m (distance)")
        ax.set_title(f"{name} sweep ({fixed}), single integrator")
        ax.set_ylim(0.0, 1.45 * max(1.0, ax.get_ylim()[1] / 1.05))
        ax.legend(loc="upper left", framealpha=0.9, ncol=2, fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_density_cbf(
    path: PathLike,
    groups_by_dc: Mapping[float, Groups],
    primary: str,
    labels: Mapping[float, str],
) -> None:
    """Fig. 7 left: density-CBF h, intervention and true distance for each d_c (ours)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(6.4, 5.8), sharex=True)
    cmap = plt.get_cmap("viridis")
    for i, (dc, groups) in enumerate(groups_by_dc.items()):
        results = groups.get(primary) or next(iter(groups.values()))
        color = cmap(i / max(1, len(groups_by_dc) - 1))
        label = labels[dc]
        for ax, column in zip(axes, ("h", "intervention", "true_min_depth")):
            t, data = _series(results, column)
            _band(ax, t, data, color, label)
            if column == "true_min_depth":
                t, clr = _series(results, "true_clearance")
                ax.plot(t, np.nanmean(clr, axis=0), color=color, ls=":", lw=1.0)
    axes[0].set_title("Density CBF h = d_c + σ(x̂) (h ≤ 0 safe)", loc="left")
    axes[0].set_ylabel("h (1/m)")
    axes[0].set_yscale("symlog", linthresh=1.0)
    axes[1].set_title("Intervention ||u - u0||", loc="left")
    axes[1].set_ylabel("m/s")
    axes[2].set_title("True min depth (solid) and true body clearance (dotted)", loc="left")
    axes[2].set_ylabel("distance (m)")
    axes[2].axhline(0.0, color="r", lw=0.8, label="collision (clearance 0)")
    axes[2].set_ylim(-0.15, 2.6)  # Past a wall the true depth reads 10 m (nothing in view).
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(loc="best", framealpha=0.8, fontsize=7)
    fig.suptitle(f"Density-CBF ablation, single integrator, predictor: {primary}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_density_slices(
    path: PathLike, slices: Sequence[Slice], start: Sequence[float] | np.ndarray
) -> None:
    """Fig. 7 right: log10 density on horizontal slices, with the start pose marked."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(slices), figsize=(4.2 * len(slices), 3.8), squeeze=False)
    for ax, (title, xs, ys, sigma) in zip(axes[0], slices):
        im = ax.imshow(
            np.log10(np.maximum(sigma, 1e-6)),
            origin="lower",
            extent=[xs[0], xs[-1], ys[0], ys[-1]],
            cmap="magma",
            vmin=-5,
            vmax=math.log10(1.0 / DENSITY_BETA),
        )
        ax.plot(start[0], start[1], "c^", ms=6, label="start")
        ax.arrow(
            start[0],
            start[1],
            0.4 * math.cos(start[3]),
            0.4 * math.sin(start[3]),
            color="c",
            width=0.02,
        )
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(False)
        ax.legend(loc="lower right", fontsize=7)
        fig.colorbar(im, ax=ax, label="log10 σ (σ in 1/m)", shrink=0.85)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
