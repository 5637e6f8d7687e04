"""NSUpdate: camera tracking against the map and online mapping on keyframes.

Tracking aligns the observed depth to the map's signed-distance field: back-projected pixels
p_C = depth * ray, mapped to the world by the current pose estimate X_WC, should sit on the
zero level set, so the residuals are r_i = sdf(X_WC p_C,i). Gauss-Newton on a left
perturbation of the pose with Huber weights converges in a few iterations from the motion-model
guess (x, y, yaw by default;
any subset of the 6 DoF by configuration); the Jacobian rows
are [grad s, p_W x grad s] with grad s from autograd through the trilinear lookup. This is the
SDF-tracking formulation of Bylow et al. / KinectFusion-style point-to-implicit alignment; it
needs no rendering, so a frame costs a few milliseconds.

Colour is not used for tracking by default: Drake's default light is a head-light, so a
surface's colour changes with the viewing direction and a view-independent colour residual
would bias the pose (the option exists for scenes with other lighting).

Online mapping fuses each keyframe's depth into the SDF (C kernel, ~5 ms) and runs a few
volume-rendering refinement steps over a window of recent keyframes per `map_step` call.
Each keyframe also carves the space it observed into the map's observed space (unknown space
renders as occupied, `nerf.observed`), so an unmapped region opens up once it has been seen.
How a keyframe is fused is the field's (`MapField.keyframe_fusion`: a dense grid with running
weights beside it, or sparse blocks that allocate where a keyframe finds surfaces). Every
frame, the map grows to hold the camera's surroundings (`NerfMap.cover`: a dense map's
window moves, a block map's grid extends), so it grows as the robot drives beyond what its
build covered.
Tracking reads the last *committed* snapshot of the map, so a mapping step running on another
thread never exposes a half-updated grid to the tracker or the predictor.

Two ways to map (`after_tracking`): inline, everything in the caller's step (insertion,
fusion, a refinement step, the commit: deterministic); or handed off (`map_inline=False`),
where the caller only decides, queueing keyframes and window moves in `inbox`
(`slam.handoff.MappingInbox`, never blocking), and the mapping thread applies them in order
(`take_inbox`) before its next `map_step`. The map lock is then taken by that thread alone.
"""

import threading
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import TYPE_CHECKING, Optional

import numpy as np
import torch

from nerfcbf_drake.nerf.map import GrowthConfig
from nerfcbf_drake.nerf.train import FrameSet, MapTrainer, TrainConfig
from nerfcbf_drake.nerf.volume_render import pixel_rays_tensor
from nerfcbf_drake.slam.handoff import MappingInbox, MappingStats

if TYPE_CHECKING:  # For annotations only.
    from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer
    from nerfcbf_drake.nerf.map import NerfMap
    from nerfcbf_drake.sensing.camera import PinholeCameraConfig

# Components of the world-frame twist (v, w) by name.
DOF_INDEX = {"x": 0, "y": 1, "z": 2, "roll": 3, "pitch": 4, "yaw": 5}


@dataclass
class TrackingConfig:
    """Gauss-Newton tracking parameters."""

    n_pixels: int = 800  # valid depth pixels sampled per frame.
    iterations: int = 10  # Gauss-Newton iterations at most.
    huber: float = 0.02  # meters; residuals beyond this get down-weighted.
    band: float = 0.12  # meters; points whose |sdf| exceeds this are outliers/unmapped.
    damping: float = 1e-6  # Levenberg damping relative to the normal matrix' diagonal.
    prior: float = 1e-3  # pull toward the guess per point: holds DoFs the view cannot see.
    # Which pose components to estimate, comma-separated from x, y, z, roll, pitch, yaw. The
    # planar robot drives at a fixed height with a level camera, so by default the height
    # stays at the motion model's value: a level camera sees the floor only at grazing
    # angles, and estimating z from it adds noise without information.
    dofs: str = "x,y,yaw"
    # Directions of the pose the view barely constrains (sliding along a flat wall filling
    # the image) keep the motion model's value: an eigenvalue of the normal matrix per point
    # below this counts as unconstrained (translations: squared SDF gradient along the
    # direction, at most 1; rotations, taken about the camera centre: times the squared lever
    # arm in m^2). The map's small systematic errors otherwise push the estimate along such
    # a direction a few mm per frame, and it drifts (measured: 9 cm in 7 s parked at a wall
    # with the weak prior alone).
    degenerate_eigen: float = 0.02
    converged_step: float = 1e-5  # stop when the update's norm (m, rad) drops below this.
    min_points: int = 30  # fewer usable points than this: keep the guess.


@dataclass
class MappingConfig:
    """Online mapping parameters."""

    keyframe_every: int = 5  # frames between keyframes (NICE-SLAM: every 5 frames).
    keyframe_translation: float = 0.3  # meters; also a keyframe after moving this far...
    keyframe_rotation: float = 0.5  # radians; ...or turning this much.
    window: int = 8  # most recent keyframes the refinement draws rays from.
    iterations_per_call: int = 3  # refinement steps per map_step call.
    fuse_keyframes: bool = True  # fuse keyframe depth into the SDF at once.
    prior_weight: float = 8.0  # fusion weight the pretrained map counts for, per observed vertex.
    train: TrainConfig = dc_field(default_factory=lambda: TrainConfig(rays_per_batch=1024))
    # How the map grows past the build's box (`NerfMap.cover`).
    growth: GrowthConfig = dc_field(default_factory=GrowthConfig)


# An observed weight (`FastDepthRenderer.observed_weight`) at least this: all eight vertices
# around the point are observed.
OBSERVED_FULL = 0.999


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def se3_exp_left(xi: np.ndarray) -> np.ndarray:
    """4x4 transform exp([v, w]) (left perturbation: applied in the world frame)."""
    v, w = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    theta = np.linalg.norm(w)
    K = _skew(w)
    if theta < 1e-9:
        R, V = np.eye(3) + K, np.eye(3) + 0.5 * K
    else:
        a, b = np.sin(theta) / theta, (1 - np.cos(theta)) / theta**2
        R = np.eye(3) + a * K + b * K @ K
        V = np.eye(3) + b * K + (1 - a) / theta**2 * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


def _twist(X: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
    """Small-motion twist (v, w) taking X_ref to X by a left perturbation (first order)."""
    D = X @ np.linalg.inv(X_ref)
    W = 0.5 * (D[:3, :3] - D[:3, :3].T)
    return np.r_[D[:3, 3], W[2, 1], W[0, 2], W[1, 0]]


class NerfSlamCore:
    """Tracking + online mapping on a NerfMap (plain Python; the Drake system wraps it)."""

    def __init__(
        self,
        nerf_map: "NerfMap",
        camera_config: "PinholeCameraConfig",
        tracking: Optional[TrackingConfig] = None,
        mapping: Optional[MappingConfig] = None,
        seed: int = 0,
    ) -> None:
        """Args:
        nerf_map: NerfMap (shared with the predictor).
        camera_config: intrinsics of the incoming frames.
        tracking: TrackingConfig.
        mapping: MappingConfig.
        seed: pixel sampling seed.
        """
        self.map = nerf_map
        self.camera_config = camera_config
        self.tracking = tracking or TrackingConfig()
        self.mapping = mapping or MappingConfig()
        self._rng = np.random.default_rng(seed)
        self._rays = pixel_rays_tensor(camera_config, nerf_map.device)
        self._keyframes: Optional[FrameSet] = None
        self._trainer: Optional[MapTrainer] = None
        m = self.mapping
        self.fusion = nerf_map.field.keyframe_fusion(
            nerf_map, m.prior_weight, m.train.max_fusion_weight, m.fuse_keyframes
        )
        self._frames_since_keyframe = 0
        self._last_keyframe_pose: Optional[np.ndarray] = None
        self._map_lock = threading.Lock()  # One mapping step at a time.
        self.inbox = MappingInbox()  # Keyframes and window moves handed to the mapping side.
        self.stats = MappingStats()  # What mapping did (throughput in metrics.json).
        self.frame_count = 0
        # The last `track` call's fit: sampled points, inlier fraction, median inlier residual.
        self.last_fit = {"points": 0, "inlier_fraction": 0.0, "residual": float("nan")}
        self.last_points: Optional[torch.Tensor] = (
            None  # The last `track` call's sampled points (N, 3), camera frame.
        )
        self.last_pixels: Optional[np.ndarray] = None  # ...and their flat pixel indices.
        self.inlier_threshold = 0.05  # m; |sdf| below this after tracking: an inlier.
        self.force_keyframe = False  # The staleness monitor asks for the next frame.

    # -- tracking ----------------------------------------------------------------------
    def _sample_points(self, depth: np.ndarray) -> Optional[torch.Tensor]:
        d = torch.as_tensor(np.asarray(depth, np.float32).reshape(-1))
        valid = torch.nonzero(torch.isfinite(d) & (d > 0)).squeeze(1)
        if valid.numel() == 0:
            return None
        n = min(self.tracking.n_pixels, valid.numel())
        pick = valid[torch.as_tensor(self._rng.choice(valid.numel(), n, replace=False))]
        self.last_pixels = pick.numpy()  # Flat pixel indices of the sampled points.
        dev = self.map.device
        return (d[pick].to(dev)[:, None] * self._rays[pick.to(dev)]).double()

    def track(self, color: np.ndarray, depth: np.ndarray, X_WC_guess: np.ndarray) -> np.ndarray:
        """Estimates the camera pose of an RGB-D frame, starting from a motion-model guess.

        Args:
            color: (h, w, 3) uint8 image (unused by the default depth-only tracker).
            depth: (h, w) float32 z-depth (inf / 0 invalid).
            X_WC_guess: (4, 4) initial pose.

        Returns:
            (4, 4) float64 pose estimate X_WC.
        """
        del color  # See the module docstring: head-light colour is view-dependent.
        X_guess = np.array(X_WC_guess, dtype=np.float64)
        X = X_guess.copy()
        p_C = self._sample_points(depth)
        self.last_points = p_C
        self.last_fit = {"points": 0, "inlier_fraction": 0.0, "residual": float("nan")}
        if p_C is None:
            return X
        X, self.last_fit = self.refine(p_C, X_guess)
        return X

    def refine(self, p_C: torch.Tensor, X_WC_guess: np.ndarray) -> tuple[np.ndarray, dict]:
        """Gauss-Newton from `X_WC_guess` on camera-frame points `p_C` (N, 3) -> (X, fit);
        `track`'s optimisation, also used by relocalisation (`slam.relocalise`)."""
        snapshot = self.map.renderer  # A consistent, committed SDF.
        field = self.map.field
        X = self._gauss_newton(p_C, np.array(X_WC_guess, dtype=np.float64), snapshot, field)
        return X, self.fit(p_C, X, snapshot)

    def fit(
        self, p_C: torch.Tensor, X: np.ndarray, snapshot: Optional["FastDepthRenderer"] = None
    ) -> dict:
        """How well the map explains the points at pose X (tracking health): their count, the
        inlier fraction (|sdf| < `inlier_threshold`) and the inliers' median |sdf|."""
        snapshot = snapshot or self.map.renderer
        R = torch.as_tensor(X[:3, :3], dtype=torch.float64, device=p_C.device)
        t = torch.as_tensor(X[:3, 3], dtype=torch.float64, device=p_C.device)
        with torch.no_grad():
            s = snapshot.field_sdf_at((p_C @ R.T + t).float()).abs().double()
        inliers = s[s < self.inlier_threshold]
        return {
            "points": int(len(s)),
            "inlier_fraction": float(len(inliers)) / max(len(s), 1),
            "residual": float(inliers.median()) if len(inliers) else float("nan"),
        }

    def _pixel_points_W(self, pick: np.ndarray, z: np.ndarray, X_WC: np.ndarray) -> torch.Tensor:
        """World points (P, 3) float32 of flat pixel indices `pick` at z-depths `z` (P,) seen
        from pose `X_WC`."""
        rays = self._rays[torch.as_tensor(pick).to(self._rays.device)]
        p_C = torch.as_tensor(np.asarray(z, np.float32)).to(rays.device)[:, None] * rays
        R = torch.as_tensor(X_WC[:3, :3], dtype=p_C.dtype, device=p_C.device)
        t = torch.as_tensor(X_WC[:3, 3], dtype=p_C.dtype, device=p_C.device)
        return p_C @ R.T + t

    def in_free_space(self, depth: np.ndarray, X_WC: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Bool (h, w): the pixels of `mask` with a return (finite, > 0) whose back-projected
        points at pose `X_WC` lie farther than the field's truncation from every surface of
        the committed map: something seen where the map holds free space (a new object)."""
        d = np.asarray(depth, np.float32).reshape(-1)
        pick = np.flatnonzero(np.asarray(mask, bool).reshape(-1) & np.isfinite(d) & (d > 0))
        out = np.zeros(d.shape, bool)
        if pick.size:
            snapshot = self.map.renderer
            with torch.no_grad():
                s = snapshot.field_sdf_at(self._pixel_points_W(pick, d[pick], X_WC))
            far = self.map.field.config.truncation * (1.0 - 1e-3)
            out[pick] = (s >= far).cpu().numpy()
        return out.reshape(np.shape(depth))

    def unexplored_pixels(
        self, depth: np.ndarray, rendered: np.ndarray, X_WC: np.ndarray
    ) -> Optional[np.ndarray]:
        """Bool (h, w): the pixels with a return that reach beyond what the map has seen:
        the map's render at pose `X_WC` (`rendered`, the committed snapshot's depth) ends at
        the boundary of unobserved space -- its hit point lies next to unobserved vertices
        -- no nearer than a voxel before the return. The map can neither explain nor contradict
        what these pixels show (a region the build never observed): they are exploration,
        not a tracking fault or staleness. A render that meets a mapped surface first is not
        unexplored, whatever lies behind it (a wrong pose shows its points there). None for a
        map without an observed grid (every vertex counts as observed)."""
        if not self.map.has_observed:
            return None
        d = np.asarray(depth, np.float32).reshape(-1)
        r = np.asarray(rendered, np.float32).reshape(-1)
        voxel = self.map.field.config.voxel_size
        with np.errstate(invalid="ignore"):
            reach = np.isfinite(d) & (d > 0) & np.isfinite(r) & (d >= r - voxel)
        pick = np.flatnonzero(reach)
        out = np.zeros(d.shape, bool)
        if pick.size:
            weight = self.map.renderer.observed_weight(self._pixel_points_W(pick, r[pick], X_WC))
            out[pick] = (weight < OBSERVED_FULL).cpu().numpy()
        return out.reshape(np.shape(depth))

    def _gauss_newton(self, p_C, X_guess, snapshot, field):
        c = self.tracking
        X = X_guess.copy()
        dofs = [DOF_INDEX[name.strip()] for name in c.dofs.split(",")]
        for _ in range(c.iterations):
            R = torch.as_tensor(X[:3, :3], dtype=torch.float64, device=p_C.device)
            t = torch.as_tensor(X[:3, 3], dtype=torch.float64, device=p_C.device)
            p_W = (p_C @ R.T + t).float().requires_grad_(True)
            s = snapshot.field_sdf_at(p_W)
            (grad,) = torch.autograd.grad(s.sum(), p_W)
            s, grad, p_W = s.detach().double(), grad.double(), p_W.detach().double()
            use = (s.abs() < c.band) & (grad.norm(dim=1) > 0.2)
            if snapshot.has_observed:
                # Next to unobserved space the SDF holds the solid stand-in (-truncation),
                # not a measurement: its zero crossing is the boundary of what the map has
                # seen, no surface to align to.
                use &= snapshot.observed_weight(p_W) >= OBSERVED_FULL
            if int(use.sum()) < c.min_points:
                break
            s, grad, p_W = s[use], grad[use], p_W[use]
            # Rotations about the camera centre c (not the world origin): the eigenvalues
            # below then mean the same wherever the world origin lies. A twist (v', w) about
            # c is the world twist (v' + c x w, w).
            J = torch.cat([grad, torch.cross(p_W - t, grad, dim=1)], dim=1)[:, dofs]
            w = torch.where(s.abs() <= c.huber, torch.ones_like(s), c.huber / s.abs())
            H = (J * w[:, None]).T @ J
            g = (J * w[:, None]).T @ s
            # Unconstrained directions of the view (eigenvalues per point below the
            # threshold) stay at the motion-model guess; a weak prior toward the guess
            # regularises the rest.
            eigenvalues, V = torch.linalg.eigh(H / len(s))
            weak = V[:, eigenvalues < c.degenerate_eigen]
            offset_world = _twist(X, X_guess)
            centre = X[:3, 3]
            offset = np.r_[offset_world[:3] - np.cross(centre, offset_world[3:]), offset_world[3:]]
            offset = torch.as_tensor(offset[dofs], dtype=H.dtype, device=H.device)
            prior = c.prior * len(s)
            eye = torch.eye(len(dofs), dtype=H.dtype, device=H.device)
            H = H + c.damping * torch.diag(torch.diagonal(H)) + prior * eye
            g = g + prior * offset
            step = -torch.linalg.solve(H, g)
            to_guess = weak @ (weak.T @ offset)
            delta = (step - weak @ (weak.T @ step) - to_guess).cpu().numpy()
            xi = np.zeros(6)
            xi[dofs] = delta
            xi[:3] += np.cross(centre, xi[3:])  # About the camera centre -> world twist.
            X = se3_exp_left(xi) @ X
            if np.linalg.norm(delta) < c.converged_step:
                break
        return X

    # -- mapping -----------------------------------------------------------------------
    def should_add_keyframe(self, X_WC: np.ndarray) -> bool:
        """Keyframe policy: every `keyframe_every` frames, or after enough motion."""
        m = self.mapping
        if self._last_keyframe_pose is None or self.force_keyframe:
            return True
        if self._frames_since_keyframe >= m.keyframe_every:
            return True
        d = np.linalg.norm(X_WC[:3, 3] - self._last_keyframe_pose[:3, 3])
        cos = (np.trace(self._last_keyframe_pose[:3, :3].T @ X_WC[:3, :3]) - 1) / 2
        turned = np.arccos(np.clip(cos, -1, 1))
        return bool(d > m.keyframe_translation or turned > m.keyframe_rotation)

    def add_keyframe(
        self,
        color: np.ndarray,
        depth: np.ndarray,
        X_WC: np.ndarray,
        counts_for_policy: bool = True,
    ) -> None:
        """Stores a keyframe and fuses its depth into the map (`MapField.keyframe_fusion`;
        a dense map with `fuse_keyframes` off only marks what it observed).

        `counts_for_policy=False` (another rig camera's frame at the same instant) leaves the
        keyframe policy's last pose and frame count to the tracked camera's keyframe."""
        depth = np.asarray(depth, np.float32)
        color = np.asarray(color, np.uint8)[..., :3]
        with self._map_lock:
            if self._keyframes is None:
                self._keyframes = FrameSet(
                    depth[None],
                    color[None],
                    np.asarray(X_WC)[None],
                    self.camera_config,
                    device=self.map.device,
                )
            else:
                self._keyframes.add(depth, color, X_WC)
            self.fusion.fuse(depth, np.asarray(X_WC), self.camera_config, self.free_depth)
            self.stats.keyframes_fused += 1
        if counts_for_policy:
            self._count_keyframe(X_WC)

    def _count_keyframe(self, X_WC: np.ndarray) -> None:
        """The keyframe policy's record of the tracked camera's last keyframe."""
        self._last_keyframe_pose = np.array(X_WC, dtype=np.float64)
        self._frames_since_keyframe = 0
        self.force_keyframe = False

    def hand_off_keyframe(
        self,
        color: np.ndarray,
        depth: np.ndarray,
        X_WC: np.ndarray,
        counts_for_policy: bool = True,
    ) -> None:
        """`add_keyframe` on the mapping side: the frame is queued (`inbox`) and inserted
        and fused by the mapping thread's next `take_inbox`; the keyframe policy counts it
        now. Never waits for the mapping thread."""
        self.inbox.put_keyframe(np.asarray(color)[..., :3], depth, X_WC)
        if counts_for_policy:
            self._count_keyframe(X_WC)

    def request_cover(self, X_WC: np.ndarray) -> bool:
        """`cover` on the mapping side: when the map must grow for a camera at `X_WC` (read
        off the grid's bounds, without the lock), queues the growth once; the mapping thread
        grows it (and commits where readers need it) at its next `take_inbox`. Returns
        whether it queued."""
        if self.inbox.cover_pending:
            return False
        box = self._cover_box(X_WC)
        if box is None or not self.map.needs_cover(*box):
            return False
        self.inbox.put_cover(X_WC)
        return True

    def take_inbox(self) -> int:
        """Applies what the control thread handed off, in order (window moves, keyframes);
        the mapping thread's call before each `map_step`. Returns the keyframes added."""
        start, added = time.perf_counter(), 0
        for item in self.inbox.take():
            added += item.apply(self)
        self.stats.rounds += 1
        self.stats.inbox_s += time.perf_counter() - start
        return added

    def _commit_map(self) -> None:
        """`NerfMap.commit`, timed (`stats`); the caller holds the map lock."""
        start = time.perf_counter()
        self.map.commit()
        self.stats.commits += 1
        self.stats.commit_s += time.perf_counter() - start

    def commit(self) -> None:
        """Publishes the map's current state to its renderer, between mapping steps (a
        mapping thread may be running)."""
        with self._map_lock:
            self._commit_map()

    def assume_free(
        self, center: np.ndarray, radius: float, min_elevation: float, body_radius: float
    ) -> int:
        """Marks what nothing has observed within `radius` of `center` and either steeper
        than `min_elevation` (rad, up or down) or within `body_radius` of it as observed free
        space (+truncation, fusion weight 0, so the first frame that sees a vertex sets its
        distance outright); returns how many vertices.

        `NerfSlam` does this at a start the map knows nothing of. A ring of level cameras
        sees all around the robot but not steeply above or below it (beyond their vertical
        half-angle), and that unknown (solid) space renders as a surface a few centimetres
        ahead of every camera's top and bottom rows, so every candidate, braking included,
        looked about to collide. A planar robot's body sweeps the horizontal slab of its
        radius; a point steeper than the cameras' half-angle lies in that slab only within
        body_radius / sin(min_elevation) of the camera (8 cm for 5 cm and 38 degrees), next to
        the body the start check keeps off every surface."""
        field = self.map.field
        if not self.map.has_observed:
            return 0
        fc = field.config
        c = torch.as_tensor(np.asarray(center, np.float32)[:3], device=field.device)
        n = torch.tensor(field.grid_shape, device=field.device)
        lo = torch.floor((c - radius - field.origin) / fc.voxel_size).long().clamp(min=0)
        hi = torch.minimum(torch.ceil((c + radius - field.origin) / fc.voxel_size).long() + 1, n)
        if (hi <= lo).any():
            return 0
        (x0, y0, z0), (x1, y1, z1) = lo.tolist(), hi.tolist()
        axes = [
            torch.arange(a, b, device=field.device, dtype=torch.float32) * fc.voxel_size
            + field.origin[i]
            for i, (a, b) in enumerate(((x0, x1), (y0, y1), (z0, z1)))
        ]
        zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        offset = torch.stack([xx, yy, zz], dim=-1) - c
        distance = offset.norm(dim=-1)
        dz = offset[..., 2].abs()
        # Steep and above or below the body's slab, or the body and the cells it touches.
        steep = (dz >= np.sin(min_elevation) * distance) & (dz > body_radius)
        near = (distance <= radius) & (
            steep | (distance <= body_radius + np.sqrt(3.0) * fc.voxel_size)
        )
        with self._map_lock:
            return self.fusion.assume_free(near, (x0, y0, z0))

    @property
    def free_depth(self) -> float:
        """The z-depth up to which a keyframe pixel with no return (+inf: nothing within the
        camera's range) opens unobserved space as free, as the map's build counted its scan's
        (`BuildConfig.free_no_return`, on for a grid cut out of a larger scene); 0: no
        evidence. A real sensor reports no return as 0 (`depth_noise`), never +inf."""
        if not self.map.metadata.get("free_no_return"):
            return 0.0
        return float(self.camera_config.depth_max - self.map.field.config.truncation)

    @property
    def keyframe_count(self) -> int:
        """The keyframes stored so far (those the mapping thread has inserted)."""
        return 0 if self._keyframes is None else len(self._keyframes)

    def map_step(
        self, iterations: Optional[int] = None, commit: bool = True
    ) -> Optional[dict[str, float]]:
        """Refines the map on the recent keyframes; returns the last loss terms (or None).

        Safe to call from a worker thread: the renderer snapshot is swapped atomically at the
        end (`NerfMap.commit`).
        """
        with self._map_lock:
            if self._keyframes is None:
                return None
            if self._trainer is None:
                # Seeded ray samples: online mapping, and so a NeRF episode, is a function
                # of its inputs, not of torch's (randomly seeded) global RNG.
                train = self.map.field.train_config(self.mapping.train, online=True)
                self._trainer = MapTrainer(self.map.field, train, seeded_ray_samples=True)
            n = len(self._keyframes)
            window = list(range(max(0, n - self.mapping.window), n))
            losses = None
            for _ in range(iterations or self.mapping.iterations_per_call):
                start = time.perf_counter()
                losses = self._trainer.step(self._keyframes, window)
                self.stats.training_steps += 1
                self.stats.training_s += time.perf_counter() - start
            if commit:
                # Within the lock: a growth (`cover`) never interleaves with a commit.
                self._commit_map()
        return losses

    def _cover_box(self, X_WC: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(lo, hi) of the box `cover` grows the map to for a camera at `X_WC`
        (`GrowthConfig.reach` around its centre); None with `GrowthConfig.grow` off."""
        growth_config = self.mapping.growth
        if not growth_config.grow:
            return None
        reach = growth_config.reach or (
            self.camera_config.depth_max + self.map.field.config.truncation
        )
        centre = np.asarray(X_WC, np.float64)[:3, 3]
        return centre - reach, centre + reach

    def cover(self, X_WC: np.ndarray) -> bool:
        """Grows the map to hold the camera's surroundings at `X_WC` (`NerfMap.cover`: the
        box of `GrowthConfig.reach`, by default depth_max plus a truncation, around the camera
        centre; a dense map's window moves where that box reaches past a closed face, a block
        map's grid extends to it), carries the fusion weights and the optimiser's moments
        along, and commits where readers need it at once (`Growth.commit_now`: a moved
        window). Nothing with `GrowthConfig.grow` off. Returns whether it grew."""
        box = self._cover_box(X_WC)
        # Decided without the lock (only the mapping side grows the map): a background
        # refinement holds it, and most frames need no growth.
        if box is None or not self.map.needs_cover(*box):
            return False
        lo, hi = box
        with self._map_lock:
            growth = self.map.cover(lo, hi)
            if growth is None:
                return False
            self.fusion.follow(growth)
            if self._trainer is not None:
                # The optimiser's moments follow their vertices: a fresh Adam would take full
                # learning-rate steps on every vertex it touches next.
                self._trainer.follow_growth(growth)
            if growth.commit_now:
                # Within the lock: a growth never interleaves with a commit.
                self._commit_map()
            self.stats.window_moves += 1
        return True

    def process(
        self, color: np.ndarray, depth: np.ndarray, X_WC_guess: np.ndarray, map_inline: bool = True
    ) -> np.ndarray:
        """One NSUpdate: track, then maybe add a keyframe and (inline) run a mapping step.

        Returns the pose estimate (4, 4).
        """
        X = self.track(color, depth, X_WC_guess)
        self.after_tracking(color, depth, X, map_inline)
        return X

    def after_tracking(
        self, color: np.ndarray, depth: np.ndarray, X_WC: np.ndarray, map_inline: bool = True
    ) -> bool:
        """The mapping half of `process` for a frame tracked at `X_WC`: maybe a keyframe.
        Inline, the map grows (`cover`), the keyframe is added and a mapping step runs, here;
        otherwise both are handed to the mapping side (`request_cover`,
        `hand_off_keyframe`), which the caller wakes. Returns whether it is a keyframe."""
        self.frame_count += 1
        self._frames_since_keyframe += 1
        if not map_inline:
            self.request_cover(X_WC)
            if not self.should_add_keyframe(X_WC):
                return False
            self.hand_off_keyframe(color, depth, X_WC)
            return True
        self.cover(X_WC)
        if not self.should_add_keyframe(X_WC):
            return False
        self.add_keyframe(color, depth, X_WC)
        self.map_step()
        return True
