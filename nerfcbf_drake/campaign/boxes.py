"""Where a campaign episode's boxes go: the world changed after the map was built.

With `CampaignConfig.boxes = [lo, hi]` every episode gets `lo`..`hi` boxes (uniform count),
drawn after its start and script from their own stream `default_rng([seed, scene, family,
r, BOX_STREAM])`, so the starts and scripts are those of the same campaign without boxes, and
every plant and predictor of one (scene, family, r) meets the same boxes.

A box is upright and spans the robot's height band: its bottom BOTTOM_BELOW_ROBOT_M below
the robot's height (the start height), its top TOP_ABOVE_ROBOT_M above it (both kept
ROOM_GAP_M inside the floor and ceiling), footprint sides uniform in FOOTPRINT_M, yaw uniform,
so a planar robot flying at that height can pass neither over nor under it. In Room1 (robot
1.0 m above the floor, ceiling 2.75 m) a box is 0.5 to 1.9 m tall, from 0.1-0.7 m above the
floor up to 1.2-2.0 m. It need not rest on the floor (Room1's rugs and furniture would leave
few spots a floor-standing box fits; a box floating above the floor would too): what the robot meets
at its height is the same.

  * The first box is *in the robot's way*: its centre lies AHEAD_M along the nominal path (the
    episode's script played by a kinematic body, cut where that path would reach the room),
    shifted sideways by at most LATERAL_M, and the body sphere on that path would touch it.
    When the path is too short for that (a script that drives into a wall within a metre),
    it is placed like the others and flagged `in_way: false`.
  * The others are *elsewhere*: centred on a uniform cell of the room's reachable free space.
    Every box is flagged `in_way` when the body on the nominal path would touch it.
  * Every box is clear of the room (`clear_of_room`: no room triangle within ROOM_GAP_M of
    it, an exact separating-axis test), of the other boxes (footprints' circumcircles apart by
    BOX_GAP_M), and of the start's margin: its footprint is at least start_margin + the body
    radius from the start, so the start's true clearance stays >= start_margin.
A box that fails a test is redrawn (PLACE_TRIES per box); a box that never fits is left out
(the count drawn is then not reached; the results table lists the boxes placed).
"""

import math
from typing import TYPE_CHECKING, List, Optional, Sequence

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.boxes import SceneBox, footprint_distance
from nerfcbf_drake.sim.policies import TELEOP_SPEED, TELEOP_YAW_RATE

if TYPE_CHECKING:
    from nerfcbf_drake.scenes.free_space import FreeSpace
    from nerfcbf_drake.scenes.scene import Scene

BOX_STREAM = 0xB0E5  # The boxes' entry in the episode's seed sequence.
FOOTPRINT_M = (0.2, 0.8)  # Footprint side lengths, m.
TOP_ABOVE_ROBOT_M = (0.2, 1.0)  # Box top above the robot's height, m.
AHEAD_M = (0.6, 3.0)  # Path length from the start to an in-way box's centre, m.
LATERAL_M = 0.15  # An in-way box's centre lies at most this far beside the path, m.
BOX_GAP_M = 0.05  # Between boxes' footprint circumcircles, m.
BOTTOM_BELOW_ROBOT_M = (0.3, 0.9)  # Box bottom below the robot's height, m.
ROOM_GAP_M = 0.05  # A box stays this far from the room's surfaces (floor, ceiling too), m.
PATH_DT_S = 0.05  # Time step of the nominal path.
PLACE_TRIES = 60  # Draws per box before it is left out.


def nominal_path(
    policy: str,
    script: Sequence[Sequence[float]],
    start: Sequence[float],
    duration: float,
    dt: float = PATH_DT_S,
) -> np.ndarray:
    """(N, 2) planar positions of a kinematic body playing the episode's script from `start`.

    A velocity script is [t, forward, left, yaw rate]; a key script's intents in {-1, 0, 1}
    are scaled by the teleop keys' speeds. The plants' own dynamics (the double integrator's
    lag, the Dubins car's missing sideways motion) are ignored: this is "where the nominal
    goes", the same for every plant.
    """
    rows = sorted((list(map(float, r)) for r in script), key=lambda r: r[0])
    scale = (
        np.array([TELEOP_SPEED, TELEOP_SPEED, TELEOP_YAW_RATE])
        if policy == "key-script"
        else np.ones(3)
    )
    times = np.array([r[0] for r in rows])
    commands = np.array([r[1:4] for r in rows]) * scale
    x, y, yaw = float(start[0]), float(start[1]), float(start[3])
    out = [(x, y)]
    for t in np.arange(0.0, duration, dt):
        k = np.searchsorted(times, t + 1e-9, side="right") - 1
        forward, left, rate = commands[k] if k >= 0 else (0.0, 0.0, 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        x += (c * forward - s * left) * dt
        y += (s * forward + c * left) * dt
        yaw += rate * dt
        out.append((x, y))
    return np.array(out)


def clear_of_room(
    box: SceneBox, vertices: npt.ArrayLike, triangles: npt.ArrayLike, gap: float = ROOM_GAP_M
) -> bool:
    """Whether no triangle of the room touches `box` grown by `gap` on every side: an exact
    separating-axis test (the box's three axes, each triangle's normal and the nine cross
    products of box axes and triangle edges), over the triangles whose bounding boxes reach
    the grown box's."""
    half = 0.5 * np.asarray(box.size, float) + gap
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # World -> box frame.
    reach = np.abs(R.T) @ half  # The grown box's world-axis half extents.
    centre = np.asarray(box.center, float)
    tri = np.asarray(vertices, float)[np.asarray(triangles)]  # (F, 3, 3).
    near = np.all((tri.min(axis=1) <= centre + reach) & (tri.max(axis=1) >= centre - reach), axis=1)
    if not near.any():
        return True
    local = (tri[near] - centre) @ R.T  # (F, 3 vertices, 3), the box axis-aligned at 0.
    edges = np.roll(local, -1, axis=1) - local  # (F, 3, 3).
    normal = np.cross(edges[:, 0], edges[:, 1])[:, None, :]
    crossed = np.cross(np.eye(3)[None, :, None, :], edges[:, None, :, :]).reshape(-1, 9, 3)
    axes = np.concatenate(
        [np.broadcast_to(np.eye(3), (len(local), 3, 3)), normal, crossed], axis=1
    )  # (F, 13, 3).
    projected = np.einsum("fak,fvk->fav", axes, local)  # (F, 13, 3 vertices).
    radius = np.abs(axes) @ half  # (F, 13).
    separated = (projected.min(axis=2) > radius) | (projected.max(axis=2) < -radius)
    degenerate = np.einsum("fak,fak->fa", axes, axes) < 1e-24  # Parallel edge: no axis.
    separated &= ~degenerate
    return bool(np.all(separated.any(axis=1)))


class BoxPlacer:
    """Draws the boxes of episodes in one scene (see the module docstring).

    Args:
        scene: the `scene.Scene` (without boxes).
        free_space: its `generator.FreeSpace` at the robot's height (start margin).
        start_margin: meters of true clearance the start keeps.
    """

    def __init__(self, scene: "Scene", free_space: "FreeSpace", start_margin: float) -> None:
        self.scene = scene
        self.free = free_space
        self.mesh = free_space.mesh
        self.start_margin = float(start_margin)
        lo, hi = scene.bounds
        self.floor_z, self.ceiling_z = float(lo[2]), float(hi[2])
        self.z = free_space.z  # The robot's height.

    def _random_box(self, rng, xy) -> Optional[SceneBox]:
        sx, sy = rng.uniform(*FOOTPRINT_M, size=2)
        top = min(self.z + rng.uniform(*TOP_ABOVE_ROBOT_M), self.ceiling_z - ROOM_GAP_M)
        bottom = max(self.z - rng.uniform(*BOTTOM_BELOW_ROBOT_M), self.floor_z + ROOM_GAP_M)
        if top <= self.z + BODY_RADIUS or bottom >= self.z - BODY_RADIUS:
            return None  # A room too low for a box spanning the robot's height.
        return SceneBox(
            center=[float(xy[0]), float(xy[1]), 0.5 * (top + bottom)],
            size=[float(sx), float(sy), float(top - bottom)],
            yaw=float(rng.uniform(-math.pi, math.pi)),
        )

    def _fits(self, box, start, placed) -> bool:
        if footprint_distance(box, np.asarray(start[:2]))[0] < self.start_margin + BODY_RADIUS:
            return False
        r = 0.5 * math.hypot(*box.size[:2])
        for other in placed:
            gap = math.hypot(box.center[0] - other.center[0], box.center[1] - other.center[1])
            if gap < r + 0.5 * math.hypot(*other.size[:2]) + BOX_GAP_M:
                return False
        return clear_of_room(box, self.scene.vertices, self.scene.triangles)

    def _reachable_path(self, path):
        """The nominal path up to where the body would touch the room."""
        z = np.full((len(path), 1), self.z)
        clearance = self.mesh.distance(np.hstack([path, z])) - BODY_RADIUS
        hit = np.flatnonzero(clearance <= 0.0)
        return path[: hit[0]] if len(hit) else path

    def _in_way_box(self, rng, start, path, placed) -> Optional[SceneBox]:
        if len(path) < 2:
            return None
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(steps)])
        if arc[-1] < AHEAD_M[0]:
            return None
        for _ in range(PLACE_TRIES):
            s = rng.uniform(AHEAD_M[0], min(AHEAD_M[1], arc[-1]))
            k = min(int(np.searchsorted(arc, s)), len(path) - 1)
            tangent = path[min(k + 1, len(path) - 1)] - path[max(k - 1, 0)]
            norm = np.linalg.norm(tangent)
            side = np.array([-tangent[1], tangent[0]]) / norm if norm > 0 else np.zeros(2)
            box = self._random_box(rng, path[k] + side * rng.uniform(-LATERAL_M, LATERAL_M))
            if box is None:
                return None
            # In the way: the body on the nominal path (up to the box) would touch it.
            if footprint_distance(box, path[: k + 1]).min() <= BODY_RADIUS and self._fits(
                box, start, placed
            ):
                return box
        return None

    def _elsewhere_box(self, rng, start, placed) -> Optional[SceneBox]:
        for _ in range(PLACE_TRIES):
            i, j = self.free.cells[rng.integers(len(self.free.cells))]
            box = self._random_box(rng, (self.free.xs[i], self.free.ys[j]))
            if box is None:
                return None
            if self._fits(box, start, placed):
                return box
        return None

    def draw(
        self,
        rng: np.random.Generator,
        count: int,
        start: Sequence[float],
        policy: str,
        script: Sequence[Sequence[float]],
        duration: float,
    ) -> List[dict]:
        """Up to `count` boxes: [{center, size, yaw, in_way}, ...] (the first one in the way
        when the nominal path leaves room for it)."""
        path = self._reachable_path(nominal_path(policy, script, start, duration))
        placed: List[SceneBox] = []
        out = []
        for n in range(count):
            box = self._in_way_box(rng, start, path, placed) if n == 0 else None
            if box is None:
                box = self._elsewhere_box(rng, start, placed)
            if box is None:
                continue
            placed.append(box)
            # Any box the body on the nominal path would touch is in the way.
            in_way = bool(len(path)) and footprint_distance(box, path).min() <= BODY_RADIUS
            out.append({**box.as_dict(), "in_way": bool(in_way)})
        return out
