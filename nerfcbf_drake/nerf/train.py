"""Training the map from RGB-D frames: projective SDF fusion, then volume-rendering refinement.

Stage 1 (`fuse_frames`) is the closed-form minimiser of the per-vertex SDF loss that
NICE-SLAM / Co-SLAM-style training optimises by gradient descent: each grid vertex in front of
or just behind an observed surface takes the weighted mean of its projective signed distances
(observed depth minus the vertex's z-depth, truncated). It costs ~30 ms per frame here and puts
the zero level set where it belongs in a single pass.

Stage 2 (`MapTrainer`) optimises all parameters (SDF grid, colour grid, colour decoder) with
Adam through the differentiable volume renderer (render.render_rays_train): an L1 depth loss
on the rendered expected depth, an L1 colour loss, a truncated-SDF loss near the surface, a
free-space loss in front of it and an eikonal regulariser on random vertices; optionally
(`w_opacity`, `n_guided`, on in the map build) an opacity loss and samples placed where the
map's own first surface lies in front of the observed one. The same trainer does online
mapping on keyframes.
"""

from dataclasses import dataclass
from typing import Any, Optional, Protocol, Sequence

import numpy as np
import numpy.typing as npt
import torch

from nerfcbf_drake.nerf import kernel, sparse_grad
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.map_field import Growth, MapField
from nerfcbf_drake.nerf.volume_render import pixel_rays_tensor, render_rays_train
from nerfcbf_drake.sensing.camera import PinholeCameraConfig


@dataclass
class TrainConfig:
    """Refinement hyper-parameters."""

    rays_per_batch: int = 2048
    n_free: int = 6  # stratified samples in front of the surface band, per ray.
    n_surface: int = 14  # stratified samples in the surface band, per ray.
    surface_radius: float = 0.08  # meters (z) half-width of the surface band.
    lr_sdf: float = 1e-3  # Adam step on SDF values (m).
    lr_color: float = 3e-2
    lr_decoder: float = 3e-3
    w_depth: float = 1.0
    w_color: float = 0.2
    w_sdf: float = 2.0
    w_free: float = 0.5
    w_eikonal: float = 0.05
    eikonal_points: int = 8192  # random vertices per step for the eikonal term.
    # The eikonal vertices lie around the batch's observed surface points (within
    # `EIKONAL_REACH` voxels) instead of anywhere in the field, so a step changes only what
    # its rays saw (online mapping on blocks sets it, `MapField.train_config`: a commit then
    # rebuilds only those blocks, `blocks.RenderBlocks.from_grid(previous=...)`).
    eikonal_near_surface: bool = False
    max_fusion_weight: float = 64.0  # cap on the running-average weight of each vertex.
    w_opacity: float = 0.0  # weight of the opacity loss: a ray must be opaque at its depth.
    n_guided: int = 0  # samples per ray where the map's own first surface lies (see step).
    guide_refresh: int = 50  # steps between snapshots of the map used for that render.
    guide_stop: float = 0.0  # the guide render stops at this transmittance (0: full render).
    # Record the grids' gradients sparsely (`nerf.sparse_grad`): the same losses, a step's
    # cost following the batch instead of the grid's size. False: autograd's dense gradients.
    sparse_grads: bool = True


# Voxels around a surface point within which `eikonal_near_surface` draws its vertices.
EIKONAL_REACH = 3

# N frames (depth images, poses, ...): one (N, ...) array or a sequence of N arrays.
Frames = np.ndarray | Sequence[np.ndarray]


class DenseGrid(Protocol):
    """What `fuse_frames` and `observed.observed_from_frames` read and write of a dense field
    (`field.SdfGridField`, which imports both modules: named by this protocol)."""

    config: Any  # field.FieldConfig
    origin: torch.Tensor  # (3,) world position of vertex (0, 0, 0).
    sdf: torch.nn.Parameter  # (1, 1, nz, ny, nx) vertex SDF.
    construct_bounds: tuple  # (lo, hi) lists the grid was built over (before padding).

    def __init__(
        self,
        lo: Sequence[float] | np.ndarray,
        hi: Sequence[float] | np.ndarray,
        config: Any = None,
        device: str | torch.device = "cpu",
    ) -> None: ...

    @property
    def device(self) -> torch.device: ...

    def vertex_points(self) -> torch.Tensor:
        """(nz, ny, nx, 3) world coordinates of the grid's vertices."""
        ...


def _to_tensor(x, device, dtype=torch.float32):
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


@torch.no_grad()
def fuse_frames(
    field: DenseGrid,
    depths: Frames,
    poses: Frames,
    camera_config: PinholeCameraConfig,
    weights: Optional[torch.Tensor] = None,
    max_weight: float = 64.0,
    progress: Any = None,
    free_depth: float = 0.0,
    free_unseen_only: bool = False,
) -> torch.Tensor:
    """Projective truncated-SDF fusion of depth frames into the field's SDF grid.

    Args:
        field: SdfGridField (modified in place).
        depths: (N, h, w) z-depth images (inf / 0 invalid).
        poses: (N, 4, 4) camera poses X_WC.
        camera_config: intrinsics of the frames.
        weights: optional (nz, ny, nx) running weights to continue from; returned updated.
        max_weight: cap of the running weights (keeps the map adaptable online).
        progress: optional tqdm-like object, `update(1)` per frame.
        free_depth: > 0: a pixel with no return (+inf, nothing within the sensor's range) is
            free space up to this z-depth (0: no evidence, as a pixel nearer than depth_min).
        free_unseen_only: no-return pixels are that evidence only for vertices nothing has
            observed yet (weight 0): they never change what the map holds (online mapping:
            a ray that returns nothing passes beside thin things).

    Returns:
        (nz, ny, nx) weight tensor.
    """
    fuse = (
        _fuse_frames_c if field.device.type == "cpu" and kernel.available() else _fuse_frames_torch
    )
    return fuse(
        field,
        depths,
        poses,
        camera_config,
        weights,
        max_weight,
        progress,
        free_depth,
        free_unseen_only,
    )


def _fuse_frames_torch(
    field: DenseGrid,
    depths: Frames,
    poses: Frames,
    camera_config: PinholeCameraConfig,
    weights: Optional[torch.Tensor],
    max_weight: float,
    progress: Any,
    free_depth: float = 0.0,
    free_unseen_only: bool = False,
) -> torch.Tensor:
    """The same fusion in torch ops (any device): every vertex projected into every frame."""
    dev = field.device
    trunc = field.config.truncation
    points = field.vertex_points().reshape(-1, 3)
    sdf = field.sdf.data.view(-1)
    if weights is None:
        weights = torch.zeros_like(sdf)
    else:
        weights = weights.view(-1)
    c = camera_config
    for depth, X in zip(depths, poses):
        X = _to_tensor(X, dev)
        D = _to_tensor(depth, dev)
        p = (points - X[:3, 3]) @ X[:3, :3]  # World -> camera: R^T (p - t).
        z = p[:, 2]
        front = z > c.depth_min
        zs = torch.where(front, z, torch.ones_like(z))
        # Pixel centres sit at integer + 0.5 (PinholeCameraConfig.pixel_rays).
        u = torch.floor(c.fx * p[:, 0] / zs + c.cx).long()
        v = torch.floor(c.fy * p[:, 1] / zs + c.cy).long()
        ok = front & (u >= 0) & (u < c.width) & (v >= 0) & (v < c.height)
        idx = torch.nonzero(ok).squeeze(1)
        d = D[v[idx], u[idx]]
        if free_depth > 0:  # No return: free up to free_depth, i.e. phi clamps to +trunc.
            free = (d == float("inf")) & (z[idx] <= free_depth)
            if free_unseen_only:
                free &= weights[idx] == 0
            d = torch.where(free, z[idx] + 2 * trunc, d)
        seen = torch.isfinite(d) & (d > 0)
        idx, d = idx[seen], d[seen]
        phi = d - z[idx]
        # Vertices far behind the surface are occluded: no information.
        keep = phi > -trunc
        idx, phi = idx[keep], phi[keep].clamp(max=trunc)
        # Behind the surface the evidence fades out linearly (as the C kernel).
        wn = torch.where(phi >= 0, torch.ones_like(phi), 1.0 + phi / trunc)
        w_old = weights[idx]
        sdf[idx] = (sdf[idx] * w_old + phi * wn) / (w_old + wn)
        weights[idx] = (w_old + wn).clamp(max=max_weight)
        if progress is not None:
            progress.update(1)
    return weights.view(field.sdf.shape[2:])


def _fuse_frames_c(
    field: DenseGrid,
    depths: Frames,
    poses: Frames,
    camera_config: PinholeCameraConfig,
    weights: Optional[torch.Tensor],
    max_weight: float,
    progress: Any,
    free_depth: float = 0.0,
    free_unseen_only: bool = False,
) -> torch.Tensor:
    """The same fusion with the C kernel (visits only each frame's frustum box)."""
    sdf = field.sdf.data[0, 0]
    if weights is None:
        weights = torch.zeros_like(sdf)
    c = camera_config
    origin = field.origin.cpu().numpy().astype(np.float64)
    sdf_np, w_np = sdf.numpy(), weights.numpy()  # Views: the kernel writes in place.
    for depth, X in zip(depths, poses):
        # Serial, ~10 ms per frame: fusion is not on the control path.
        kernel.fuse_depth(
            sdf_np,
            w_np,
            depth,
            X,
            origin=origin,
            voxel_size=float(field.config.voxel_size),
            truncation=float(field.config.truncation),
            max_weight=float(max_weight),
            fx=c.fx,
            fy=c.fy,
            cx=c.cx,
            cy=c.cy,
            depth_min=c.depth_min,
            free_depth=float(free_depth),
            free_unseen_only=free_unseen_only,
        )
        if progress is not None:
            progress.update(1)
    return weights


class FrameSet:
    """RGB-D frames with poses, on the map's device, from which training rays are drawn."""

    def __init__(
        self,
        depths: Frames,
        colors: Frames,
        poses: Frames,
        camera_config: PinholeCameraConfig,
        device: str | torch.device = "cpu",
        excluded: Optional[np.ndarray] = None,
    ):
        """`excluded`: optional (N, h, w) bool, pixels no ray is ever drawn from (a region
        left out of the scan: their colour must not train the field either)."""
        self.camera_config = camera_config
        self.device = torch.device(device)
        self.depth = _to_tensor(depths, device).reshape(len(depths), -1)
        self.color = _to_tensor(colors, device, torch.uint8).reshape(len(colors), -1, 3)
        self.poses = _to_tensor(poses, device)
        self.rays_c = pixel_rays_tensor(camera_config, device)
        self.excluded = None
        if excluded is not None and np.asarray(excluded).any():
            self.excluded = torch.as_tensor(np.asarray(excluded, bool), device=self.device).reshape(
                len(depths), -1
            )
            if bool(self.excluded.all()):
                raise ValueError("every pixel of the frames is excluded: nothing to train on")

    def __len__(self) -> int:
        return self.depth.shape[0]

    def add(self, depth: npt.ArrayLike, color: npt.ArrayLike, X_WC: npt.ArrayLike) -> None:
        """Appends one frame."""
        self.depth = torch.cat([self.depth, _to_tensor(depth, self.device).reshape(1, -1)])
        self.color = torch.cat(
            [self.color, _to_tensor(color, self.device, torch.uint8).reshape(1, -1, 3)]
        )
        self.poses = torch.cat([self.poses, _to_tensor(X_WC, self.device)[None]])
        if self.excluded is not None:
            self.excluded = torch.cat([self.excluded, torch.zeros_like(self.excluded[:1])])

    def sample(
        self,
        n: int,
        generator: Optional[torch.Generator] = None,
        frames: Optional[Sequence[int] | torch.Tensor] = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """n random rays -> origins (n,3), dirs (n,3), depth (n,), rgb (n,3) in [0, 1]."""
        count = len(self) if frames is None else len(frames)
        f = torch.randint(0, count, (n,), device=self.device, generator=generator)
        if frames is not None:
            f = torch.as_tensor(frames, device=self.device)[f]
        pix = torch.randint(0, self.depth.shape[1], (n,), device=self.device, generator=generator)
        if self.excluded is not None:
            f, pix = self._redraw_excluded(f, pix, count, frames, generator)
        X = self.poses[f]
        dirs = torch.einsum("nij,nj->ni", X[:, :3, :3], self.rays_c[pix])
        return (X[:, :3, 3], dirs, self.depth[f, pix], self.color[f, pix].float() / 255.0)

    def _redraw_excluded(self, f, pix, count, frames, generator):
        """Redraws the excluded pixels among (f, pix) until none is left (rejection)."""
        for _ in range(1000):
            bad = torch.nonzero(self.excluded[f, pix]).squeeze(1)
            if len(bad) == 0:
                return f, pix
            k = torch.randint(0, count, (len(bad),), device=self.device, generator=generator)
            f[bad] = k if frames is None else torch.as_tensor(frames, device=self.device)[k]
            pix[bad] = torch.randint(
                0, self.depth.shape[1], (len(bad),), device=self.device, generator=generator
            )
        raise RuntimeError("could not draw training rays outside the excluded pixels")


class LazyAdam:
    """Adam that updates only the entries of dense grid parameters that received a gradient.

    A training batch touches a few percent of the grid's vertices; dense Adam would still pay
    ~10 passes over all ~4M entries per step (most of a step's time on this CPU) and keep
    moving untouched vertices on stale momentum. Bias correction uses the global step count,
    as TensorFlow's LazyAdam does. The gradient is the parameters' dense `.grad` or what a
    `sparse_grad.GradSink` accumulated for them (`step(sink)`, C kernel); an entry whose
    gradient is exactly zero is left alone either way. `clip` (lo, hi): each updated entry is
    kept within it (the SDF's truncation band).
    """

    def __init__(
        self,
        params: Sequence[torch.Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        clip: Optional[tuple[float, float]] = None,
    ):
        self.params = list(params)
        self.lr, self.betas, self.eps, self.clip = lr, betas, eps, clip
        self.state: list[tuple[torch.Tensor, ...]] = [
            (torch.zeros_like(p), torch.zeros_like(p)) for p in self.params
        ]
        self.steps = 0

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, sink: Optional[sparse_grad.GradSink] = None) -> int:
        """One update; returns how many entries it changed."""
        self.steps += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.steps, 1 - b2**self.steps
        lo, hi = self.clip if self.clip is not None else (-np.inf, np.inf)
        changed = 0
        for p, (m, v) in zip(self.params, self.state):
            acc = sink.gradient(p, create=False) if sink is not None else None
            if acc is not None and acc.count and p.grad is None:
                changed += kernel.sparse_adam(
                    p.data[0].numpy(),
                    m[0].numpy(),
                    v[0].numpy(),
                    acc.grad,
                    acc.mark,
                    acc.touched,
                    acc.count,
                    lr=self.lr,
                    beta1=b1,
                    beta2=b2,
                    bias1=c1,
                    bias2=c2,
                    eps=self.eps,
                    lo=lo,
                    hi=hi,
                )
                acc.count = 0
                continue
            if p.grad is None:
                continue
            g = p.grad.reshape(-1)
            if acc is not None and acc.count:  # Both: the dense gradient plus the sink's.
                g = g + torch.from_numpy(acc.dense()).reshape(-1)
                acc.clear()
            idx = torch.nonzero(g).squeeze(1)
            if idx.numel() == 0:
                continue
            gi = g[idx]
            mf, vf, pf = m.view(-1), v.view(-1), p.data.view(-1)
            mi = mf[idx].mul_(b1).add_(gi, alpha=1 - b1)
            vi = vf[idx].mul_(b2).addcmul_(gi, gi, value=1 - b2)
            mf[idx], vf[idx] = mi, vi
            pf[idx] = (pf[idx] - self.lr * (mi / c1) / ((vi / c2).sqrt_() + self.eps)).clamp_(
                lo, hi
            )
            changed += int(idx.numel())
        return changed


class MapTrainer:
    """Adam on the field through the differentiable renderer (pretraining and online mapping).

    The field is any `map_field.MapField`: its `sdf` and `color_grid` parameters take
    `LazyAdam` steps (gradients recorded sparsely where the kernel has them), its decoder
    Adam's; the field draws the eikonal term's vertices (`MapField.eikonal_values`) and
    refuses what it cannot train (`MapField.check_trainable`)."""

    def __init__(
        self,
        field: MapField,
        config: Optional[TrainConfig] = None,
        seed: int = 0,
        seeded_ray_samples: bool = False,
    ):
        """`seeded_ray_samples`: the renderer's stratified ray samples come from this
        trainer's seeded generator too, not torch's global RNG (online mapping: an episode
        must not depend on what the process drew before; the map build seeds the global RNG
        itself and keeps it)."""
        self.field = field
        self.seeded_ray_samples = seeded_ray_samples
        self.config = config or TrainConfig()
        c = self.config
        field.check_trainable(c)
        trunc = field.config.truncation
        self.grid_optimizers = [
            LazyAdam([field.sdf], c.lr_sdf, clip=(-trunc, trunc)),
            LazyAdam([field.color_grid], c.lr_color),
        ]
        # Sparse grid gradients (`nerf.sparse_grad`) where the kernel has them; one sink, so
        # its accumulators are allocated once.
        self.sink = (
            sparse_grad.GradSink()
            if (c.sparse_grads and sparse_grad.available(field.device))
            else None
        )
        self.optimizer = torch.optim.Adam(field.decoder.parameters(), lr=c.lr_decoder)
        self.generator = torch.Generator(device=field.device)
        self.generator.manual_seed(seed)
        self._guide: Optional[FastDepthRenderer] = None
        self._steps = 0

    @torch.no_grad()
    def follow_growth(self, growth: Growth) -> None:
        """Carries the grid optimisers' moments along a growth of the map
        (`map_field.Growth.carry`: moved with a dense map's window, entries that entered at
        zero; a block map's pools stay in place, `follow_pool` takes new slots). The step
        count, and so the bias correction, goes on."""
        for opt, colour in zip(self.grid_optimizers, (False, True)):
            for m, v in opt.state:
                for moment in (m, v):
                    carried = growth.carry(moment, colour)
                    if carried is not moment:
                        moment.copy_(carried)
        self._guide = None  # A renderer of the map before it grew.

    @torch.no_grad()
    def follow_pool(self) -> None:
        """Takes the field's parameters as the grid optimisers' where they changed (a block
        field's grown pools after fusion allocated blocks, `BlockSdfField.sync`; a dense
        grid's never change), the SDF's and the colour's: slots keep their index, so the
        moments carry over and the new blocks' start at zero (as a window's entering
        vertices do)."""
        for opt, p in zip(self.grid_optimizers, (self.field.sdf, self.field.color_grid)):
            old = opt.params[0]
            if p is old:
                continue
            if (
                p.shape[:2] != old.shape[:2]
                or p.shape[3:] != old.shape[3:]
                or p.shape[2] < old.shape[2]
            ):
                raise ValueError(
                    f"the block pool shrank or changed layout: "
                    f"{tuple(old.shape)} -> {tuple(p.shape)}"
                )
            n = old.shape[2]
            moments = []
            for a in opt.state[0]:
                grown = torch.zeros_like(p)
                grown[:, :, :n] = a
                moments.append(grown)
            if self.sink is not None:
                self.sink.forget(old)
            opt.params[0], opt.state[0] = p, tuple(moments)

    def step(
        self, frames: FrameSet, frame_indices: Optional[Sequence[int] | torch.Tensor] = None
    ) -> dict[str, float]:
        """One optimisation step on a random batch of rays; returns the loss terms (floats)."""
        c, field = self.config, self.field
        self.follow_pool()
        o, d, depth, rgb = frames.sample(c.rays_per_batch, self.generator, frame_indices)
        cam = frames.camera_config
        guide = None
        if c.n_guided > 0:
            # Where the map renders a surface in front of the observed one (a fattened
            # silhouette, a floater), a few samples go there: random free-space samples
            # almost never meet a thin false surface.
            if self._guide is None or self._steps % max(c.guide_refresh, 1) == 0:
                self._guide = FastDepthRenderer(field, FastRenderConfig(tile=1))
            guide, _ = self._guide.render_rays(o, d, cam, stop_transmittance=c.guide_stop or None)
        self._steps += 1
        with sparse_grad.collecting(self.sink):  # None: autograd's dense gradients.
            loss, terms = self._loss(o, d, depth, rgb, cam, guide)
        self.optimizer.zero_grad(set_to_none=True)
        for opt in self.grid_optimizers:
            opt.zero_grad()
        loss.backward()
        self.optimizer.step()
        for opt in self.grid_optimizers:
            opt.step(self.sink)  # Each updated SDF entry stays within the truncation band.
        if self.sink is None:
            field.clamp_()  # As the dense path always did (the whole grid).
        return {k: float(v.detach()) for k, v in terms.items()}

    def _loss(self, o, d, depth, rgb, cam, guide):
        """The training loss of a batch of rays and its terms."""
        c, field = self.config, self.field
        out = render_rays_train(
            field,
            o,
            d,
            depth,
            c.n_free,
            c.n_surface,
            c.surface_radius,
            near=cam.depth_min,
            far=cam.depth_max,
            with_color=c.w_color > 0,
            guide_depth=guide,
            n_guided=c.n_guided,
            generator=self.generator if self.seeded_ray_samples else None,
        )
        valid = torch.isfinite(depth) & (depth > 0)
        gt = torch.where(valid, depth, torch.zeros_like(depth))
        loss_depth = ((out["depth"] - gt).abs() * valid).sum() / valid.sum().clamp_min(1)
        # Not rendered when it has no weight (geometry-only training skips the lookups).
        loss_color = (
            (out["color"] - rgb).abs().mean()
            if out["color"] is not None
            else torch.zeros((), device=depth.device)
        )
        # SDF targets from the observed depth (z-units; truncated).
        t, sdf = out["t"], out["sdf"]
        phi = gt[:, None] - t
        near_surface = valid[:, None] & (phi.abs() < c.surface_radius)
        free = valid[:, None] & (phi > field.config.truncation)
        loss_sdf = (((sdf - phi) ** 2) * near_surface).sum() / near_surface.sum().clamp_min(1)
        trunc = field.config.truncation
        loss_free = (((sdf - trunc).clamp(max=0.0) ** 2) * free).sum() / free.sum().clamp_min(1)
        loss_eik = self._eikonal(o + d * gt[:, None], valid)
        # Opacity: every valid ray must be opaque by the end of its surface band. The depth L1
        # alone misses a half-transparent thin part: it only sees the band's own weights.
        loss_opacity = ((1.0 - out["acc"]).clamp_min(0.0) * valid).sum() / valid.sum().clamp_min(1)
        loss = (
            c.w_depth * loss_depth
            + c.w_color * loss_color
            + c.w_sdf * loss_sdf
            + c.w_free * loss_free
            + c.w_eikonal * loss_eik
        )
        if c.w_opacity > 0:
            loss = loss + c.w_opacity * loss_opacity
        terms = {
            "loss": loss,
            "depth": loss_depth,
            "color": loss_color,
            "sdf": loss_sdf,
            "free": loss_free,
            "eikonal": loss_eik,
            "opacity": loss_opacity,
        }
        return loss, terms

    def _eikonal(self, surface=None, valid=None):
        """(|grad sdf| - 1)^2 by central differences at random vertices near the surface
        (with `eikonal_near_surface`: around the batch's (R, 3) `surface` points where
        `valid`)."""
        near = None
        if self.config.eikonal_near_surface and surface is not None:
            if not bool(valid.any()):  # No surface in this batch: nothing to regularise.
                return torch.zeros((), device=self.field.device)
            near = surface[valid].detach()
        values = self.field.eikonal_values(
            self.config.eikonal_points, self.generator, near, EIKONAL_REACH
        )
        return self._eikonal_of(values)

    def _eikonal_of(self, values):
        """The eikonal loss of (7, n) SDF values: n vertices and their six neighbours."""
        center, xp, xm, yp, ym, zp, zm = values
        trunc = self.field.config.truncation
        band = center.detach().abs() < 0.5 * trunc
        inv = 0.5 / self.field.config.voxel_size
        gx = (xp - xm) * inv
        gy = (yp - ym) * inv
        gz = (zp - zm) * inv
        norm = torch.sqrt(gx * gx + gy * gy + gz * gz + 1e-12)
        return (((norm - 1.0) ** 2) * band).sum() / band.sum().clamp_min(1)
