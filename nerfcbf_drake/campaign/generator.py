"""Reproducible episodes: where each starts and what its nominal asks for.

A campaign's cells are scenes x plants x predictors x families, in that nesting order. Episode
i belongs to cell i mod (number of cells) and is that cell's repetition r = i div (number of
cells). Its random draws come from `numpy.random.default_rng([seed, scene, family, r])`, so

  * episode i depends only on the campaign's settings, its seed and i (never on which worker
    runs it, in which order, or on what ran before), and
  * the plants and predictors of one (scene, family, r) share the same start and script:
    their rows compare like with like.

Episode i's run seed (the CBF's candidates, SLAM) is (seed * 1000003 + i) mod 2^31, except in
the `paper-runs` family, the paper experiments' protocol, where repetition r of every cell runs
with seed + r and that seed also draws the start's perturbation.

**Start poses** are uniform in the room's connected free space at the robot's height (the
scene's default start height): a 5 cm grid of that plane keeps the points whose true
clearance (exact distance to the mesh minus the body radius) is at least `start_margin`,
flood-fills from the scene's default start (so nothing inside furniture or outside the walls),
picks a cell uniformly, jitters within it and re-checks the exact clearance. Yaw is uniform.
With `start_radius` > 0 the fill stops that far (in the plane) from the default start, so a big
scene's starts lie in its neighbourhood (and the fill costs a room's, not the scene's).
A robot that climbs starts uniformly in the connected free *volume* instead (the same fill on
a 10 cm cubic grid of the scene's whole height, `free_space.FreeSpace(volume=True)`, with the
robot's bounding radius as its body), so at random heights; the planar robots' starts, and so
their episodes, are what they were.

**Nominal families** (`FAMILY_HELP`): scripts of desired body velocities [forward, left,
yaw_rate] held piecewise constant (`policies.VelocityScriptPolicy`; the double integrator
tracks them with the teleop keys' proportional law, the accelerations a person's keys
produce; the Dubins car drops `left`), or, for `teleop`, key presses and releases played into
the real `TeleopPolicy` (`policies.KeyScriptPolicy`). For a robot that climbs the rows are
[forward, left, up, yaw_rate]: the planar families keep up = 0 (level flight at the start's
height), the 3-D families (`config.CLIMB_FAMILIES`, for robots that climb only) climb,
descend, fly in any 3-D direction or at the floor, the ceiling or the nearest surface.
"""

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, List, Optional, Tuple

import numpy as np

from nerfcbf_drake.campaign.config import CLIMB_FAMILIES, CampaignConfig
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes import free_space
from nerfcbf_drake.scenes.boxes import SceneBox
from nerfcbf_drake.sim.policies import ScriptSegment

if TYPE_CHECKING:
    from nerfcbf_drake.campaign.boxes import BoxPlacer
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.robots.robot import Robot
    from nerfcbf_drake.scenes.mesh_distance import MeshDistance
    from nerfcbf_drake.scenes.scene import Scene

FREE_GRID_M = 0.05  # Spacing of the free-space grid.
FREE_GRID_3D_M = 0.10  # Spacing of the free-volume grid (a robot that climbs).
CLIMB_CONE_DEG = 30.0  # climb / descend: directions within this of straight up / down.
GRADIENT_STEP_M = 1e-3  # Central differences of the mesh distance (the nearest surface).
SEGMENT_S = (1.0, 2.5)  # A person changes the command every 1 to 2.5 s.
MIN_SPEED_FRACTION = 0.3  # Scripted speeds are uniform in [0.3, 1] x the campaign's speed.
FORWARD_CONE_DEG = 30.0  # forward / reverse: directions within this of straight ahead / back.
STRAFE_CONE_DEG = 20.0  # strafe: directions within this of straight left / right.
YAW_RATE_MAX = 0.8  # rad/s: the largest yaw rate of the scripted families.
SPIN_RATE = (0.8, 1.6)  # rad/s: spin-and-go's spin.
SPIN_S = (0.8, 2.0)  # s: spin-and-go's spin duration.
TELEOP_PRESS_S = (0.3, 2.5)  # s: how long a synthetic key press lasts.
TELEOP_GAP_S = (0.1, 0.8)  # s: a person's pause between releasing a key and the next press.
START_TRIES = 200  # Rejection-sampling budget for one start pose.
# paper: the scene's default start (Room1: the paper's, 2.5 m from the wall, facing it) moved
# uniformly within these in x and y, and turned uniformly within this in yaw.
PAPER_START_XY_M = 0.10
PAPER_START_YAW_DEG = 5.0
# paper-runs: the paper experiments' protocol. Repetition r runs with seed `seed + r` (the
# CBF's candidates), and that seed moves the default start by N(0, these) in x, y and yaw.
PAPER_RUNS_JITTER_M = 0.02
PAPER_RUNS_JITTER_DEG = 1.0

FAMILY_HELP = {
    "forward": "mostly forward (within 30 deg of straight ahead, inside the camera's view), "
    "speed 0.3-1 x speed, small yaw rates; new command every 1-2.5 s",
    "any": "any planar direction and yaw rate (|yaw rate| <= 0.8 rad/s); every 1-2.5 s",
    "reverse": "backing up (within 30 deg of straight back), small yaw rates; every 1-2.5 s",
    "strafe": "sideways (within 20 deg of left or right), small yaw rates; every 1-2.5 s "
    "(the Dubins car keeps only the forward part)",
    "spin-and-go": "spin in place 0.8-2 s at 0.8-1.6 rad/s, then drive forward 1-2.5 s; repeat",
    "adversarial": "drive at full speed at the nearest obstacle at the robot's height "
    "(direction from ground truth at the start; ground truth chooses the "
    "nominal only, never what the filter sees)",
    "teleop": "the real TeleopPolicy fed synthetic key presses (0.3-2.5 s, auto-repeat) and "
    "releases (0.1-0.8 s pauses): forward, back, strafe, turn, forward+turn",
    "paper": f"the paper's manoeuvre: the scene's default start (Room1: 2.5 m from the wall, "
    f"facing it) moved uniformly within +-{PAPER_START_XY_M:g} m in x and y and "
    f"+-{PAPER_START_YAW_DEG:g} deg in yaw, then straight ahead at "
    f"run.forward_magnitude (policy forward); not in the default families",
    "climb": "climbing (within 30 deg of straight up), speed 0.3-1 x speed, small yaw rates; "
    "every 1-2.5 s (robots that climb)",
    "descend": "descending (within 30 deg of straight down), speed 0.3-1 x speed, small yaw "
    "rates; every 1-2.5 s (robots that climb)",
    "any-3d": "any 3-D direction (uniform on the sphere), speed 0.3-1 x speed, |yaw rate| <= "
    "0.8 rad/s; every 1-2.5 s (robots that climb)",
    "adversarial-3d": "fly at full speed at the floor (straight down), the ceiling (straight "
    "up) or the nearest surface in 3-D (furniture, a wall), one of the three drawn uniformly "
    "(ground truth chooses the nominal only; robots that climb)",
    "paper-runs": f"the paper experiments' runs (diagrams.paper_experiments): repetition r "
    f"runs with seed `seed + r` (in every cell), which moves the scene's default start by "
    f"N(0, {PAPER_RUNS_JITTER_M:g} m) in x and y and N(0, {PAPER_RUNS_JITTER_DEG:g} deg) in "
    f"yaw and draws the CBF's candidates; then straight ahead at run.forward_magnitude "
    f"(policy forward); not in the default families",
}


@dataclass
class EpisodeSpec:
    """One episode, complete: `teleop_config` turns it into a `TeleopConfig`."""

    episode_id: int
    scene: str  # scene file ('' for the shipped Room1).
    scene_name: str
    dynamics: str
    predictor: str
    family: str
    repetition: int
    seed: int  # the episode's TeleopConfig seed (the CBF's candidates, SLAM).
    start: List[float]  # [x, y, z, yaw].
    policy: str  # velocity-script | key-script.
    script: List[List[float]]  # [[start_s, c0, c1, c2], ...] ([.., c3] for a robot that climbs).
    # Boxes put in after mapping (campaign.boxes): [{center, size, yaw, in_way}, ...].
    boxes: List[dict] = field(default_factory=list)


class FreeSpace(free_space.FreeSpace):
    """The connected free space of a scene at one height, or its free volume
    (`nerfcbf_drake.scenes.free_space`), with the start sampling and the nearest-obstacle
    directions the families need.

    Args:
        scene: a `scene.Scene`.
        mesh_distance: its `MeshDistance`.
        seed_pose: the pose the flood fill starts from ([x, y, z, yaw]; z is the height).
        margin: meters of true clearance required.
        radius: meters from the seed the fill may reach (None: the whole bounding box).
        body_radius: meters; the body's radius the clearance is counted beyond.
        volume: the free volume of a robot that climbs (module docstring).
    """

    def __init__(
        self,
        scene: "Scene",
        mesh_distance: "MeshDistance",
        seed_pose: Sequence[float] | np.ndarray,
        margin: float,
        spacing: float = FREE_GRID_M,
        radius: Optional[float] = None,
        body_radius: float = BODY_RADIUS,
        volume: bool = False,
    ) -> None:
        super().__init__(
            scene,
            mesh_distance,
            seed_pose,
            margin,
            spacing=spacing,
            radius=radius,
            body_radius=body_radius,
            volume=volume,
        )
        self._section_cache: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self._section_z = math.nan

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """A uniform start in the reachable free cells, with exact clearance >= margin: (x, y)
        in the plane, (x, y, z) in a volume."""
        for _ in range(START_TRIES):
            cell = self.cells[rng.integers(len(self.cells))]
            centre = np.array([a[k] for a, k in zip(self.axes, cell)])
            p = centre + rng.uniform(-0.5, 0.5, len(self.axes)) * self.spacing
            point = np.array([[p[0], p[1], p[2] if self.volume else self.z]])
            if self.mesh.distance(point)[0] - self.body_radius >= self.margin:
                return p
        raise RuntimeError(f"no start pose with the required clearance after {START_TRIES} tries")

    def nearest_surface_direction(self, p: Sequence[float] | np.ndarray) -> np.ndarray:
        """Unit world-frame (x, y, z) direction from `p` to the nearest surface point in 3-D
        (minus the mesh distance's gradient, by central differences)."""
        p = np.asarray(p, dtype=np.float64)[:3]
        steps = GRADIENT_STEP_M * np.vstack([np.eye(3), -np.eye(3)])
        d = self.mesh.distance(p[None] + steps)
        gradient = (d[:3] - d[3:]) / (2.0 * GRADIENT_STEP_M)
        n = np.linalg.norm(gradient)
        return -gradient / n if n > 0 else np.array([0.0, 0.0, -1.0])

    def nearest_obstacle_direction(
        self, xy: Sequence[float] | np.ndarray, z: Optional[float] = None
    ) -> np.ndarray:
        """Unit world-frame (x, y) direction from `xy` to the nearest surface point at height
        `z` (default: the robot's, the plane's): the closest point of the mesh's
        cross-section by the plane z = height (the floor and the ceiling are not obstacles
        one can drive at)."""
        a, b = self._section(self.z if z is None else float(z))
        if len(a) == 0:
            return np.array([1.0, 0.0])
        ab = b - a
        t = np.clip(
            np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18),
            0.0,
            1.0,
        )
        closest = a + t[:, None] * ab
        gap = closest - xy
        k = int(np.argmin(np.einsum("ij,ij->i", gap, gap)))
        n = np.linalg.norm(gap[k])
        return gap[k] / n if n > 0 else np.array([1.0, 0.0])

    def _section(self, z: float) -> Tuple[np.ndarray, np.ndarray]:
        """2D segments (a, b) where the mesh's triangles cross the plane z (the last height
        asked for is kept)."""
        if self._section_cache is None or self._section_z != z:
            self._section_z = z
            tri = self.mesh.vertices[self.mesh.triangles]  # (F, 3, 3).
            side = tri[:, :, 2] - z
            crossings = []
            for i, j in ((0, 1), (1, 2), (2, 0)):
                crosses = side[:, i] * side[:, j] < 0.0
                t = np.where(
                    crosses, side[:, i] / np.where(crosses, side[:, i] - side[:, j], 1.0), 0.0
                )
                p = tri[:, i, :2] + t[:, None] * (tri[:, j, :2] - tri[:, i, :2])
                crossings.append(np.where(crosses[:, None], p, np.nan))
            points = np.stack(crossings, axis=1)  # (F, 3 edges, 2); NaN where no crossing.
            ok = np.isfinite(points[:, :, 0])
            keep = ok.sum(axis=1) == 2  # A triangle crossing the plane crosses two edges.
            pairs = points[keep][ok[keep]].reshape(-1, 2, 2)
            self._section_cache = (pairs[:, 0], pairs[:, 1])
        return self._section_cache


def _segments(rng, duration, draw):
    """Piecewise-constant segments [start, *draw(rng)] with lengths uniform in SEGMENT_S."""
    out, t = [], 0.0
    while t < duration:
        out.append([t, *draw(rng)])
        t += rng.uniform(*SEGMENT_S)
    return out


def _direction_draw(speed, centre_deg, cone_deg, yaw_max, either_side=False):
    def draw(rng):
        centre = centre_deg * (rng.choice([-1.0, 1.0]) if either_side else 1.0)
        angle = math.radians(centre + rng.uniform(-cone_deg, cone_deg))
        v = speed * rng.uniform(MIN_SPEED_FRACTION, 1.0)
        return [v * math.cos(angle), v * math.sin(angle), rng.uniform(-yaw_max, yaw_max)]

    return draw


def _cone_draw_3d(
    speed: float, axis_z: float, cone_deg: float, yaw_max: float
) -> Callable[[np.random.Generator], List[float]]:
    """[forward, left, up, yaw_rate]: a direction uniform on the cap within `cone_deg` of
    vertical (`axis_z` +1 up, -1 down; 180 deg: the whole sphere), speed 0.3-1 x `speed`."""

    def draw(rng: np.random.Generator) -> List[float]:
        cos_theta = rng.uniform(math.cos(math.radians(cone_deg)), 1.0)
        sin_theta = math.sqrt(max(0.0, 1.0 - cos_theta**2))
        phi = rng.uniform(-math.pi, math.pi)
        v = speed * rng.uniform(MIN_SPEED_FRACTION, 1.0)
        return [
            v * sin_theta * math.cos(phi),
            v * sin_theta * math.sin(phi),
            axis_z * v * cos_theta,
            rng.uniform(-yaw_max, yaw_max),
        ]

    return draw


def _body_frame(world: np.ndarray, yaw: float) -> np.ndarray:
    """A world-frame (x, y[, z]) vector in the frame of a body at heading `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    body = np.array(world, dtype=np.float64)
    body[:2] = [c * world[0] + s * world[1], -s * world[0] + c * world[1]]
    return body


def climb_family_script(
    family: str,
    rng: np.random.Generator,
    duration: float,
    speed: float,
    start: Sequence[float],
    free_space: FreeSpace,
) -> Tuple[str, List[List[float]]]:
    """(policy name, script rows [[t, forward, left, up, yaw_rate], ...]) of one episode of a
    3-D family (`config.CLIMB_FAMILIES`)."""
    if family == "climb":
        return "velocity-script", _segments(
            rng, duration, _cone_draw_3d(speed, 1.0, CLIMB_CONE_DEG, 0.5 * YAW_RATE_MAX)
        )
    if family == "descend":
        return "velocity-script", _segments(
            rng, duration, _cone_draw_3d(speed, -1.0, CLIMB_CONE_DEG, 0.5 * YAW_RATE_MAX)
        )
    if family == "any-3d":
        return "velocity-script", _segments(
            rng, duration, _cone_draw_3d(speed, 1.0, 180.0, YAW_RATE_MAX)
        )
    if family == "adversarial-3d":
        target = ("floor", "ceiling", "nearest")[int(rng.integers(3))]
        world = {
            "floor": np.array([0.0, 0.0, -1.0]),
            "ceiling": np.array([0.0, 0.0, 1.0]),
        }.get(target)
        if world is None:
            world = free_space.nearest_surface_direction(start[:3])
        body = speed * _body_frame(world, start[3])
        return "velocity-script", [[0.0, *map(float, body), 0.0]]
    raise ValueError(f"unknown 3-D family '{family}'")


def family_script(
    family: str,
    rng: np.random.Generator,
    duration: float,
    speed: float,
    start: Sequence[float],
    free_space: FreeSpace,
    climbs: bool = False,
) -> Tuple[str, List[List[float]]]:
    """(policy name, script rows [[t, c0, c1, c2], ...]) of one episode of `family`; for a
    robot that `climbs`, rows [[t, forward, left, up, yaw], ...] (the planar families at
    up = 0, the 3-D families' own)."""
    if family in CLIMB_FAMILIES:
        return climb_family_script(family, rng, duration, speed, start, free_space)
    policy, rows = _planar_family_script(family, rng, duration, speed, start, free_space)
    if climbs:  # Level flight: up = 0 (no R / F key held in a key script).
        rows = [[*row[:3], 0.0, row[3]] for row in rows]
    return policy, rows


def _planar_family_script(
    family: str,
    rng: np.random.Generator,
    duration: float,
    speed: float,
    start: Sequence[float],
    free_space: FreeSpace,
) -> Tuple[str, List[List[float]]]:
    """(policy name, script rows [[t, c0, c1, c2], ...]) of one episode of a planar family."""
    if family == "forward":
        return "velocity-script", _segments(
            rng, duration, _direction_draw(speed, 0.0, FORWARD_CONE_DEG, 0.5 * YAW_RATE_MAX)
        )
    if family == "any":
        return "velocity-script", _segments(
            rng, duration, _direction_draw(speed, 0.0, 180.0, YAW_RATE_MAX)
        )
    if family == "reverse":
        return "velocity-script", _segments(
            rng, duration, _direction_draw(speed, 180.0, FORWARD_CONE_DEG, 0.5 * YAW_RATE_MAX)
        )
    if family == "strafe":
        return "velocity-script", _segments(
            rng,
            duration,
            _direction_draw(speed, 90.0, STRAFE_CONE_DEG, 0.25 * YAW_RATE_MAX, either_side=True),
        )
    if family == "spin-and-go":
        rows, t = [], 0.0
        while t < duration:
            rows.append([t, 0.0, 0.0, rng.choice([-1.0, 1.0]) * rng.uniform(*SPIN_RATE)])
            t += rng.uniform(*SPIN_S)
            rows.append([t, speed * rng.uniform(0.5, 1.0), 0.0, 0.0])
            t += rng.uniform(*SEGMENT_S)
        return "velocity-script", rows
    if family == "adversarial":
        world = free_space.nearest_obstacle_direction(start[:2], start[2])
        body = _body_frame(world, start[3])
        return "velocity-script", [[0.0, speed * body[0], speed * body[1], 0.0]]
    if family == "teleop":
        # Key intents [forward, left, yaw] in {-1, 0, 1}; [0, 0, 0] is every key released.
        choices = (
            [1, 0, 0],
            [-1, 0, 0],
            [0, 1, 0],
            [0, -1, 0],
            [0, 0, 1],
            [0, 0, -1],
            [1, 0, 1],
            [1, 0, -1],
        )
        weights = np.array([0.35, 0.12, 0.08, 0.08, 0.08, 0.08, 0.105, 0.105])
        rows, t = [], 0.0
        while t < duration:
            rows.append([t, *map(float, choices[rng.choice(len(choices), p=weights)])])
            t += rng.uniform(*TELEOP_PRESS_S)
            rows.append([t, 0.0, 0.0, 0.0])
            t += rng.uniform(*TELEOP_GAP_S)
        return "key-script", rows
    raise ValueError(f"unknown family '{family}'")


def paper_start(scene: "Scene", rng: np.random.Generator) -> List[float]:
    """The `paper` family's start: the scene's default start pose, perturbed (module top)."""
    from nerfcbf_drake.scenes.scene import default_start_pose

    x, y, z, yaw = (float(v) for v in default_start_pose(scene))
    dx, dy = rng.uniform(-PAPER_START_XY_M, PAPER_START_XY_M, 2)
    dyaw = math.radians(rng.uniform(-PAPER_START_YAW_DEG, PAPER_START_YAW_DEG))
    return [x + float(dx), y + float(dy), z, yaw + dyaw]


def paper_run_start(scene: "Scene", seed: int) -> List[float]:
    """The `paper-runs` family's start of the run with `seed` (module top)."""
    from nerfcbf_drake.scenes.scene import default_start_pose

    rng = np.random.default_rng([seed, 7])
    start = np.asarray(default_start_pose(scene), dtype=np.float64).copy()
    start[:2] += rng.normal(0.0, PAPER_RUNS_JITTER_M, size=2)
    start[3] += math.radians(rng.normal(0.0, PAPER_RUNS_JITTER_DEG))
    return [float(v) for v in start]


class EpisodeGenerator:
    """Episode i of a campaign, on demand (see the module docstring).

    Loads each scene once and builds its free space on first use.
    """

    def __init__(self, config: CampaignConfig) -> None:
        self.config = config
        self.scenes = list(config.scenes) or [""]
        self.cells = [
            (s, d, p, f)
            for s in range(len(self.scenes))
            for d in config.robots
            for p in config.predictors
            for f in config.families
        ]
        self._scenes: dict = {}
        self._loaded: dict = {}
        self._placers: dict = {}
        self._volumes: dict = {}
        self._robots: dict = {}

    def __len__(self) -> int:
        return self.config.episodes

    def placer(self, index: int) -> "BoxPlacer":
        """The `boxes.BoxPlacer` of scene `index`, made once."""
        if index not in self._placers:
            from nerfcbf_drake.campaign.boxes import BoxPlacer

            scene, _, free = self.scene(index)
            self._placers[index] = BoxPlacer(scene, free, self.config.start_margin)
        return self._placers[index]

    def loaded_scene(self, index: int) -> "Scene":
        """The `Scene` of scene `index`, loaded once (without its free space)."""
        if index not in self._scenes:
            from nerfcbf_drake.scenes.scene import load_scene

            self._scenes[index] = load_scene(
                self.scenes[index] or None, up=self.config.run.scene_up
            )
        return self._scenes[index]

    def scene(self, index: int) -> Tuple["Scene", "MeshDistance", FreeSpace]:
        """(Scene, MeshDistance, FreeSpace) of scene `index`, built once."""
        if index not in self._loaded:
            from nerfcbf_drake.evaluation.collision import scene_distance
            from nerfcbf_drake.scenes.scene import default_start_pose

            scene = self.loaded_scene(index)
            distance = scene_distance(scene)
            free = FreeSpace(
                scene,
                distance,
                default_start_pose(scene),
                self.config.start_margin,
                radius=self.config.start_radius or None,
            )
            self._loaded[index] = (scene, distance, free)
        return self._loaded[index]

    def robot(self, name: str) -> "Robot":
        """The robot `name` with the campaign's run options (its default model), made once."""
        if name not in self._robots:
            run = dataclasses.replace(self.config.run, robot=name, model="")
            self._robots[name] = run.make_robot()
        return self._robots[name]

    def free_space(self, index: int, robot: str) -> FreeSpace:
        """Where episodes of `robot` start in scene `index`: the plane of `scene(index)`, or
        for a robot that climbs the free volume for its bounding radius, built once."""
        made = self.robot(robot)
        if not made.model.can_climb:
            return self.scene(index)[2]
        radius = made.collision.bounding_radius()
        key = (index, radius)
        if key not in self._volumes:
            from nerfcbf_drake.scenes.scene import default_start_pose

            scene, distance, _ = self.scene(index)
            self._volumes[key] = FreeSpace(
                scene,
                distance,
                default_start_pose(scene),
                self.config.start_margin,
                spacing=FREE_GRID_3D_M,
                radius=self.config.start_radius or None,
                body_radius=radius,
                volume=True,
            )
        return self._volumes[key]

    def spec(self, i: int) -> EpisodeSpec:
        """Episode `i`'s spec (IndexError outside the campaign)."""
        if not 0 <= i < self.config.episodes:
            raise IndexError(f"episode {i} is outside 0..{self.config.episodes - 1}")
        scene_index, dynamics, predictor, family = self.cells[i % len(self.cells)]
        repetition = i // len(self.cells)
        family_index = list(self.config.families).index(family)
        rng = np.random.default_rng([self.config.seed, scene_index, family_index, repetition])
        # The paper's families start from the default start: no free space to build.
        scene = self.loaded_scene(scene_index)
        seed = int((self.config.seed * 1_000_003 + i) % 2**31)
        script: List[List[float]] = []
        if family == "paper":
            start, policy = paper_start(scene, rng), "forward"
        elif family == "paper-runs":
            seed = int((self.config.seed + repetition) % 2**31)
            start, policy = paper_run_start(scene, seed), "forward"
        else:
            free = self.free_space(scene_index, dynamics)
            p = free.sample(rng)
            z = float(p[2]) if free.volume else free.z
            start = [float(p[0]), float(p[1]), z, float(rng.uniform(-math.pi, math.pi))]
            policy, script = family_script(
                family,
                rng,
                self.config.episode_seconds,
                self.config.speed,
                start,
                free,
                climbs=free.volume,
            )
        boxes = []
        if self.config.boxes:
            # Their own stream: the start and script are those of the campaign without boxes.
            from nerfcbf_drake.campaign.boxes import BOX_STREAM

            box_rng = np.random.default_rng(
                [self.config.seed, scene_index, family_index, repetition, BOX_STREAM]
            )
            count = int(box_rng.integers(self.config.boxes[0], self.config.boxes[1] + 1))
            # The paper's `forward` policy drives straight ahead at its magnitude.
            path_script = (
                script
                if policy != "forward"
                else [[0.0, self.config.run.forward_magnitude, 0.0, 0.0]]
            )
            boxes = self.placer(scene_index).draw(
                box_rng, count, start, policy, path_script, self.config.episode_seconds
            )
        return EpisodeSpec(
            episode_id=i,
            scene=self.scenes[scene_index],
            scene_name=scene.name,
            dynamics=dynamics,
            predictor=predictor,
            family=family,
            repetition=repetition,
            seed=seed,
            start=start,
            policy=policy,
            script=[[float(v) for v in row] for row in script],
            boxes=boxes,
        )


def teleop_config(
    config: CampaignConfig, spec: EpisodeSpec, out: Optional[str] = ""
) -> "TeleopConfig":
    """The `TeleopConfig` of one episode: the campaign's shared `run` options (with its
    `nerf_nav`) plus the spec."""
    return dataclasses.replace(
        config.run,
        nerf_nav=config.nerf_nav,
        robot=spec.dynamics,
        model="",  # The robot's default top-level model.
        predictor=spec.predictor,
        controller=config.controller,
        scene=str(spec.scene),
        start=list(spec.start),
        duration=config.episode_seconds,
        headless=True,
        seed=spec.seed,
        out=out or "",
        policy=spec.policy,
        script=[ScriptSegment(row[0], list(row[1:])) for row in spec.script],
        boxes=[SceneBox(b["center"], b["size"], b["yaw"]) for b in spec.boxes],
    ).validate()
