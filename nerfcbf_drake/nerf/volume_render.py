"""Differentiable volume rendering of the SDF field in PyTorch: reference, baseline, training.

All renderers share one quadrature. Rays are parametrised by z-depth t (camera-frame
directions scaled to unit z, as `PinholeCameraConfig.pixel_rays`), so the expected termination
sum_i w_i t_i is directly the z-depth that the sensor reports. Opacity follows NeuS: a segment
whose SDF drops
from s0 to s1 has alpha = (Phi(s0) - Phi(s1)) / Phi(s0), Phi the logistic CDF of scale beta,
and its weight is placed at the centroid of the logistic pdf over the segment (closed form for
an SDF linear along the segment). Both are exact for planar surfaces at any sample spacing, so
sparse and dense samplings of the same field agree wherever the field is locally planar, and
the expected termination sits on the SDF zero crossing at every incidence angle.

- `render_depth_full`: the reference: uniform samples every few millimetres along the whole
  ray, no skipping. Slow; used to validate the accelerated renderer.
- `render_depth_nice`: the naive NICE-SLAM-style baseline for the benchmark: 32 uniform
  samples plus 16 importance samples drawn from the coarse weights, through the same field.
- `render_rays_train`: depth-guided samples around the observed depth (as NICE-SLAM and
  Co-SLAM do in mapping) for the training losses; differentiable w.r.t. the field.

Depth conventions (as Drake's sensor): accumulated opacity below `HIT_OPACITY` reads +inf
(nothing hit), beyond `depth_max` +inf, nearer than `depth_min` 0.
"""

from typing import Optional

import numpy.typing as npt
import torch
import torch.nn.functional as F

from nerfcbf_drake.nerf.map_field import MapField
from nerfcbf_drake.sensing.camera import PinholeCameraConfig

HIT_OPACITY = 0.5  # A ray counts as hitting a surface once half of it has terminated.


def pixel_rays_tensor(
    camera_config: PinholeCameraConfig, device: str | torch.device = "cpu"
) -> torch.Tensor:
    """(h*w, 3) float32 camera-frame ray directions with unit z."""
    rays = camera_config.pixel_rays().reshape(-1, 3)
    return torch.as_tensor(rays, dtype=torch.float32, device=device)


def world_rays(X_WC: torch.Tensor, rays_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera poses (N, 4, 4) and camera rays (P, 3) -> origins (N, 1, 3), directions (N, P, 3)."""
    R = X_WC[:, :3, :3]
    origins = X_WC[:, None, :3, 3]
    dirs = torch.einsum("nij,pj->npi", R, rays_c)
    return origins, dirs


def _logistic_cdf(s, beta):
    return torch.sigmoid(s / beta)


def _centroid_antiderivative(s, beta):
    """Antiderivative in s of s * pdf(s) for the logistic pdf of scale beta."""
    return s * torch.sigmoid(s / beta) - beta * F.softplus(s / beta)


def segment_alpha(s0: torch.Tensor, s1: torch.Tensor, beta: float) -> torch.Tensor:
    """NeuS opacity of segments whose SDF runs s0 -> s1: (Phi(s0) - Phi(s1)) / Phi(s0), >= 0."""
    c0, c1 = _logistic_cdf(s0, beta), _logistic_cdf(s1, beta)
    return ((c0 - c1) / c0.clamp_min(1e-10)).clamp(0.0, 1.0)


def segment_fraction(s0: torch.Tensor, s1: torch.Tensor, beta: float) -> torch.Tensor:
    """Where, as a fraction of the segment, its weight is centred (exact for a linear SDF).

    The NeuS weight along a ray through a plane is the logistic pdf of the SDF; its centroid
    over [s1, s0] maps linearly back onto the segment.
    """
    ds = s0 - s1
    ok = ds > 1e-4 * beta
    c0, c1 = _logistic_cdf(s0, beta), _logistic_cdf(s1, beta)
    mass = (c0 - c1).clamp_min(1e-12)
    centroid = (_centroid_antiderivative(s0, beta) - _centroid_antiderivative(s1, beta)) / mass
    frac = (s0 - centroid) / torch.where(ok, ds, torch.ones_like(ds))
    return torch.where(ok, frac.clamp(0.0, 1.0), torch.full_like(ds, 0.5))


def composite(
    t: torch.Tensor, sdf: torch.Tensor, beta: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights of the segments between sorted samples (NeuS quadrature).

    For a ray through a surface the transmittance is Phi(sdf) with Phi the logistic CDF of
    scale beta, so the expected termination is the SDF zero crossing at any incidence angle
    (unbiased, unlike VolSDF's point density, whose bias grows to centimetres at grazing
    angles for beta ~ 1 cm).

    Args:
        t: (R, K) sorted z-depth samples.
        sdf: (R, K) signed distances at the samples.
        beta: logistic scale (m).

    Returns:
        weights (R, K-1), weight centres in t (R, K-1), final transmittance (R,).
    """
    s0, s1 = sdf[:, :-1], sdf[:, 1:]
    alpha = segment_alpha(s0, s1, beta)
    survive = torch.cumprod(1.0 - alpha + 1e-10, dim=1)
    trans = torch.cat([torch.ones_like(survive[:, :1]), survive[:, :-1]], dim=1)
    weights = trans * alpha
    centre = t[:, :-1] + segment_fraction(s0, s1, beta) * (t[:, 1:] - t[:, :-1])
    return weights, centre, survive[:, -1]


def finalize_depth(
    depth: torch.Tensor, acc: torch.Tensor, camera_config: PinholeCameraConfig
) -> torch.Tensor:
    """Applies the sensor conventions: no hit or beyond range -> inf, too near -> 0."""
    inf = torch.full_like(depth, float("inf"))
    depth = torch.where((acc < HIT_OPACITY) | ~torch.isfinite(depth), inf, depth)
    depth = torch.where(depth > camera_config.depth_max, inf, depth)
    return torch.where(depth < camera_config.depth_min, torch.zeros_like(depth), depth)


def _ray_box(origins, dirs, lo, hi, t_near, t_far):
    """Per-ray [t0, t1] inside the box (origins (R,3), dirs (R,3)); t1 < t0 when missed."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    ta, tb = (lo - origins) * inv, (hi - origins) * inv
    t0 = torch.minimum(ta, tb).amax(dim=1).clamp_min(t_near)
    t1 = torch.maximum(ta, tb).amin(dim=1).clamp_max(t_far)
    return t0, t1


def _as_tensor_poses(field, X_WC):
    X = torch.as_tensor(X_WC, dtype=torch.float32, device=field.device)
    return X[None] if X.ndim == 2 else X


def _box(field):
    lo, hi = field.bounds()
    dev = field.device
    return (
        torch.tensor(lo, dtype=torch.float32, device=dev),
        torch.tensor(hi, dtype=torch.float32, device=dev),
    )


def _flat_world_rays(field, X_WC, camera_config):
    """Every pixel ray of every pose: origins (N*h*w, 3), directions (N*h*w, 3), and N."""
    X = _as_tensor_poses(field, X_WC)
    origins, dirs = world_rays(X, pixel_rays_tensor(camera_config, field.device))
    n, p = dirs.shape[:2]
    return origins.expand(n, p, 3).reshape(-1, 3), dirs.reshape(-1, 3), n


@torch.no_grad()
def render_depth_full(
    field: MapField,
    X_WC: npt.ArrayLike,
    camera_config: PinholeCameraConfig,
    step: float = 0.003,
    chunk: int = 512,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference renderer: uniform samples every `step` (in z, meters) over the grid box.

    Returns (N, h, w) float32 z-depth with the sensor conventions, and (N, h, w) opacity.
    """
    o, d, n = _flat_world_rays(field, X_WC, camera_config)
    lo, hi = _box(field)
    t0, t1 = _ray_box(o, d, lo, hi, camera_config.near_clip, camera_config.depth_max * 1.05)
    depth = torch.full((o.shape[0],), float("inf"), device=field.device)
    acc = torch.zeros(o.shape[0], device=field.device)
    beta = field.config.beta
    for a in range(0, o.shape[0], chunk):
        b = min(a + chunk, o.shape[0])
        oo, dd, s0, s1 = o[a:b], d[a:b], t0[a:b], t1[a:b]
        valid = s1 > s0
        if not valid.any():
            continue
        span = float((s1 - s0)[valid].max())
        k = int(span / step) + 2
        frac = torch.arange(k, device=field.device, dtype=torch.float32) * step
        t = s0[:, None] + frac[None, :]
        t = torch.minimum(t, s1[:, None].clamp_min(s0[:, None]))
        pts = oo[:, None, :] + t[..., None] * dd[:, None, :]
        sdf = field.query_sdf(pts)
        w, tm, _ = composite(t, sdf, beta)
        ws = w.sum(dim=1)
        acc[a:b] = ws
        depth[a:b] = torch.where(
            ws > 0, (w * tm).sum(dim=1) / ws.clamp_min(1e-12), torch.full_like(ws, float("inf"))
        )
    depth = finalize_depth(depth, acc, camera_config)
    shape = (n,) + camera_config.shape
    return depth.reshape(shape), acc.reshape(shape)


def _sample_pdf(edges, weights, n_samples):
    """Deterministic inverse-CDF samples (R, n) from piecewise-constant weights over bins."""
    pdf = weights + 1e-5
    pdf = pdf / pdf.sum(dim=1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=1)], dim=1)
    u = (torch.arange(n_samples, device=edges.device, dtype=edges.dtype) + 0.5) / n_samples
    u = u.expand(cdf.shape[0], n_samples).contiguous()
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[1] - 1)
    c0, c1 = cdf.gather(1, idx - 1), cdf.gather(1, idx)
    e0, e1 = edges.gather(1, idx - 1), edges.gather(1, idx)
    frac = (u - c0) / (c1 - c0).clamp_min(1e-12)
    return e0 + frac * (e1 - e0)


@torch.no_grad()
def render_depth_nice(
    field: MapField,
    X_WC: npt.ArrayLike,
    camera_config: PinholeCameraConfig,
    n_uniform: int = 32,
    n_importance: int = 16,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Naive NICE-SLAM-style renderer: 32 uniform + 16 importance samples per ray.

    Samples span [near_clip, depth_max] like a renderer without empty-space knowledge.
    Returns (N, h, w) depth with the sensor conventions and (N, h, w) opacity.
    """
    o, d, n = _flat_world_rays(field, X_WC, camera_config)
    near, far = camera_config.near_clip, camera_config.depth_max
    t = torch.linspace(near, far, n_uniform, device=field.device).expand(o.shape[0], n_uniform)
    sdf = field.query_sdf(o[:, None] + t[..., None] * d[:, None])
    w, _, _ = composite(t, sdf, field.config.beta)
    t_fine = _sample_pdf(t.contiguous(), w, n_importance)
    sdf_fine = field.query_sdf(o[:, None] + t_fine[..., None] * d[:, None])
    t_all, order = torch.sort(torch.cat([t, t_fine], dim=1), dim=1)
    sdf_all = torch.cat([sdf, sdf_fine], dim=1).gather(1, order)
    w, tm, _ = composite(t_all, sdf_all, field.config.beta)
    acc = w.sum(dim=1)
    depth = (w * tm).sum(dim=1) / acc.clamp_min(1e-12)
    depth = finalize_depth(depth, acc, camera_config)
    shape = (n,) + camera_config.shape
    return depth.reshape(shape), acc.reshape(shape)


def render_rays_train(
    field: MapField,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    depth_gt: torch.Tensor,
    n_free: int = 8,
    n_surface: int = 16,
    radius: float = 0.08,
    near: float = 0.05,
    far: float = 8.0,
    with_color: bool = True,
    guide_depth: Optional[torch.Tensor] = None,
    n_guided: int = 0,
    generator: Optional[torch.Generator] = None,
) -> dict:
    """Depth-guided stratified sampling and rendering of training rays.

    Args:
        field: the map's field (`map_field.MapField`).
        origins, dirs: (R, 3) world ray origins and unit-z directions.
        depth_gt: (R,) observed z-depth (inf or 0 where the sensor saw nothing valid).
        n_free: stratified samples between `near` and the surface band.
        n_surface: stratified samples in [depth - radius, depth + radius] (z-units).
        radius: half-width of the surface band in z (m).
        near, far: z-range for rays without a valid depth.
        with_color: also render colour.
        guide_depth: (R,) depth the current map renders for these rays (or None). Where it
            lies in front of the surface band (the map shows a surface that the frame does
            not), `n_guided` extra samples go to [guide - radius, guide + radius], so the
            losses see that surface; elsewhere they are extra free-space samples.
        n_guided: number of those samples per ray.
        generator: the torch.Generator of the stratified offsets; None: torch's global one
            (which a process seeds at random unless someone calls torch.manual_seed).

    Returns:
        dict with depth (R,), acc (R,), color (R, 3) or None, t (R, K), sdf (R, K) samples.
    """
    dev = field.device
    r = origins.shape[0]
    valid = torch.isfinite(depth_gt) & (depth_gt > 0)
    surf = torch.where(valid, depth_gt, torch.full_like(depth_gt, far))
    band_lo = (surf - radius).clamp_min(near)
    # Stratified: one uniform random sample per bin.
    u_free = (
        torch.arange(n_free, device=dev) + torch.rand(r, n_free, device=dev, generator=generator)
    ) / n_free
    t_free = near + u_free * (band_lo - near)[:, None]
    u_surf = torch.arange(n_surface, device=dev) + torch.rand(
        r, n_surface, device=dev, generator=generator
    )
    t_surf = band_lo[:, None] + u_surf / n_surface * (surf + radius - band_lo)[:, None]
    if n_guided > 0:
        g = guide_depth if guide_depth is not None else torch.full_like(depth_gt, far)
        g = g.to(dev)
        ahead = valid & torch.isfinite(g) & (g < band_lo)
        lo = torch.where(ahead, (g - radius).clamp_min(near), torch.full_like(g, near))
        hi = torch.where(ahead, torch.minimum(g + radius, band_lo), band_lo)
        u_g = torch.arange(n_guided, device=dev) + torch.rand(
            r, n_guided, device=dev, generator=generator
        )
        t_g = lo[:, None] + u_g / n_guided * (hi - lo)[:, None]
        t_free = torch.sort(torch.cat([t_free, t_g], dim=1), dim=1).values
    t = torch.cat([t_free, t_surf], dim=1)
    pts = origins[:, None, :] + t[..., None] * dirs[:, None, :]
    sdf = field.query_sdf(pts)
    w, tm, _ = composite(t, sdf, field.config.beta)
    acc = w.sum(dim=1)
    depth = (w * tm).sum(dim=1) / acc.clamp_min(1e-6)
    color = None
    if with_color:
        mid = origins[:, None, :] + tm[..., None] * dirs[:, None, :]
        color = (w[..., None] * field.query_color(mid)).sum(dim=1)
    return {"depth": depth, "acc": acc, "color": color, "t": t, "sdf": sdf}
