"""Renderer numerics: analytic fields, accelerated vs full volume render, backends, device."""

import dataclasses

import numpy as np
import pytest
import torch
from box_rooms import small_box_map
from conftest import kernel_or_skip

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.nerf.depth_renderer import MIN_TRANSMITTANCE, FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.volume_render import render_depth_full, render_depth_nice
from nerfcbf_drake.sensing.camera import (
    PinholeCameraConfig,
    cbf_camera_config,
    planar_poses_to_X_WC,
)

SMALL_CAMERA = PinholeCameraConfig(width=40, height=24, fx=20.0, fy=20.0, cx=19.95, cy=11.95)


def _plane_field(distance, device="cpu"):
    """A wall x = distance (free space at x < distance) in a 4 x 3 x 2.5 m grid."""
    field = SdfGridField([-2.0, -1.5, 0.0], [2.0, 1.5, 2.5], FieldConfig(), device=device)
    with torch.no_grad():
        p = field.vertex_points()
        t = field.config.truncation
        field.sdf.copy_((distance - p[..., 0]).clamp(-t, t)[None, None])
    return field


def _true_plane_depth(camera, X, distance, bounds=None):
    """Analytic z-depth of the plane x = distance for a camera pose X_WC (inf outside bounds)."""
    d = camera.pixel_rays() @ X[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (distance - X[0, 3]) / d[..., 0]
        z = np.where(d[..., 0] > 0, z, np.inf)
        if bounds is not None:
            hit = X[:3, 3] + z[..., None] * d
            inside = np.all((hit >= bounds[0] - 1e-6) & (hit <= bounds[1] + 1e-6), axis=-1)
            z = np.where(inside, z, np.inf)
    return z


def _backends():
    """Both backends; without the compiled kernel only torch (a failure under
    NERFCBF_REQUIRE_KERNEL=1, see conftest.kernel_or_skip)."""
    return ["torch", "c"] if kernel_or_skip(skip=False) else ["torch"]


@pytest.mark.parametrize("distance", [0.8, 1.37])
def test_plane_renders_its_distance(distance):
    field = _plane_field(distance)
    # Head-on and oblique (yaw 0.5 rad), both from x = 0, 1 m up.
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0], [0.0, 0.1, 1.2, 0.5]])
    true = np.stack([_true_plane_depth(SMALL_CAMERA, x, distance, field.bounds()) for x in X])
    full, _ = render_depth_full(field, X, SMALL_CAMERA)
    np.testing.assert_allclose(full.numpy(), true, atol=1e-3)
    for backend in _backends():
        fast, _ = FastDepthRenderer(field, FastRenderConfig(backend=backend)).render(
            X, SMALL_CAMERA
        )
        np.testing.assert_allclose(fast.numpy(), true, atol=1e-3, err_msg=backend)


def test_empty_map_and_rays_leaving_the_map_read_inf():
    field = SdfGridField([-2.0, -1.5, 0.0], [2.0, 1.5, 2.5], FieldConfig())
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]])
    for backend in _backends():
        depth, acc = FastDepthRenderer(field, FastRenderConfig(backend=backend)).render(
            X, SMALL_CAMERA
        )
        assert depth.dtype == torch.float32
        assert torch.isinf(depth).all() and (acc < 1e-3).all()
    # Looking away from a wall at x = 1.5 (yaw pi): nothing in range.
    wall = _plane_field(1.5)
    back = planar_poses_to_X_WC([[0.0, 0.0, 1.0, np.pi]])
    depth, _ = FastDepthRenderer(wall).render(back, SMALL_CAMERA)
    assert torch.isinf(depth).all()
    full, _ = render_depth_full(wall, back, SMALL_CAMERA)
    assert torch.isinf(full).all()


def test_beyond_depth_max_reads_inf():
    camera = PinholeCameraConfig(
        width=40, height=24, fx=20.0, fy=20.0, cx=19.95, cy=11.95, depth_max=1.0, far_clip=2.0
    )
    field = _plane_field(1.5)
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]])
    depth, _ = FastDepthRenderer(field).render(X, camera)
    assert torch.isinf(depth).all()


def test_backends_agree_on_a_trained_map():
    kernel_or_skip()
    field = small_box_map().field
    X = planar_poses_to_X_WC([[-0.5, 0.2, 1.0, 0.3], [0.4, -0.6, 0.9, 2.5]])
    cam = cbf_camera_config()
    c, _ = FastDepthRenderer(field, FastRenderConfig(backend="c")).render(X, cam)
    t, _ = FastDepthRenderer(field, FastRenderConfig(backend="torch")).render(X, cam)
    finite = torch.isfinite(c) & torch.isfinite(t)
    assert (torch.isfinite(c) == torch.isfinite(t)).float().mean() > 0.999
    assert (c[finite] - t[finite]).abs().max() < 2e-3


def test_accelerated_renderer_matches_full_volume_render():
    """The accelerated renderer must agree with the full render within the accuracy targets."""
    field = small_box_map().field
    cam = cbf_camera_config()
    X = planar_poses_to_X_WC(
        [[-0.8, -0.5, 1.0, 0.4], [0.5, 0.6, 1.3, -2.0], [-1.2, 0.9, 0.7, -0.8]]
    )
    fast, _ = FastDepthRenderer(field).render(X, cam)
    full, _ = render_depth_full(field, X, cam, step=0.003)
    fast, full = fast.numpy(), full.numpy()
    both = np.isfinite(fast) & np.isfinite(full)
    assert (np.isfinite(fast) != np.isfinite(full)).mean() < 0.005
    err = np.abs(fast[both] - full[both])
    assert err.mean() < 0.005  # meters; the map's own accuracy target is 1.5 cm.
    for a, b in zip(fast, full):
        assert abs(np.min(a[np.isfinite(a)]) - np.min(b[np.isfinite(b)])) < 0.01


def test_tile_start_keeps_the_depths():
    """The tiles' shared, cone-marched start depth must skip only empty space."""
    field = small_box_map().field
    cam = cbf_camera_config()
    X = planar_poses_to_X_WC([[-0.8, -0.5, 1.0, 0.4], [0.5, 0.6, 1.3, -2.0]])
    for backend in _backends():
        per_ray, _ = FastDepthRenderer(field, FastRenderConfig(backend=backend, tile=1)).render(
            X, cam
        )
        tiled, _ = FastDepthRenderer(field, FastRenderConfig(backend=backend, tile=4)).render(
            X, cam
        )
        assert (torch.isfinite(per_ray) != torch.isfinite(tiled)).float().mean() < 1e-3
        both = torch.isfinite(per_ray) & torch.isfinite(tiled)
        assert (per_ray[both] - tiled[both]).abs().mean() < 2e-3, backend
        for a, b in zip(per_ray, tiled):
            assert abs(a[torch.isfinite(a)].min() - b[torch.isfinite(b)].min()) < 2e-3
    if "c" in _backends():
        renderer = FastDepthRenderer(field, FastRenderConfig(backend="c"))
        with pytest.raises(ValueError, match="bundles"):  # Bundles of another tile size.
            kernel.render_depth(
                renderer._sdf_np,
                renderer._skip_np,
                renderer.march_settings(cam),
                X,
                renderer._rays(cam, "cpu").numpy(),
                1,
                image_shape=cam.shape,
                tile=8,
                bundles=renderer._bundles(cam),
            )


def test_render_rays_matches_the_image_render():
    """Arbitrary rays (the training guide) render as the same pixels of an image do."""
    field = small_box_map().field
    cam = cbf_camera_config()
    X = planar_poses_to_X_WC([[-0.8, -0.5, 1.0, 0.4]])
    rays = torch.as_tensor(cam.pixel_rays().reshape(-1, 3), dtype=torch.float32)
    dirs = rays @ torch.as_tensor(X[0][:3, :3], dtype=torch.float32).T
    origins = torch.as_tensor(X[0][:3, 3], dtype=torch.float32).expand_as(dirs)
    for backend in _backends():
        renderer = FastDepthRenderer(field, FastRenderConfig(backend=backend, tile=1))
        image, image_acc = renderer.render(X, cam)
        image, image_acc = image.reshape(-1)[::7], image_acc.reshape(-1)[::7]
        depth, acc = renderer.render_rays(origins[::7], dirs[::7], cam)
        hit = acc >= 0.5
        assert torch.equal(hit, image_acc >= 0.5), backend
        assert (depth[hit] - image[hit]).abs().max() < 1e-4, backend
        # Stopping at 90% transmittance gives where the first surface begins: never behind.
        first, first_acc = renderer.render_rays(
            origins[::7], dirs[::7], cam, stop_transmittance=0.9
        )
        assert (first_acc[hit] >= 0.1).all() and (first[hit] <= depth[hit] + 1e-4).all()


def test_nice_baseline_renders_the_same_field():
    field = _plane_field(1.37)
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]])
    true = _true_plane_depth(SMALL_CAMERA, X[0], 1.37)
    nice, _ = render_depth_nice(field, X, SMALL_CAMERA)
    assert nice.shape == (1, 24, 40)
    err = np.abs(nice.numpy()[0] - true)
    assert np.median(err[np.isfinite(err)]) < 0.05


def test_density_queries():
    field = _plane_field(1.0)
    points = torch.tensor([[0.0, 0.0, 1.0], [0.99, 0.0, 1.0], [1.2, 0.0, 1.0]])
    sigma = field.query_density(points)
    beta = field.config.beta
    assert sigma[0] < 1e-3 / beta  # free space
    assert sigma[2] > 0.99 / beta  # inside matter
    assert sigma[0] < sigma[1] < sigma[2]


def test_device_argument_is_respected():
    field = SdfGridField([0, 0, 0], [1, 1, 1], FieldConfig(), device="cpu")
    assert field.sdf.device.type == "cpu" and field.device.type == "cpu"
    assert next(field.decoder.parameters()).device.type == "cpu"
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device here")
    gpu = _plane_field(1.0, device="cuda")
    assert gpu.sdf.is_cuda
    renderer = FastDepthRenderer(gpu)
    assert renderer.backend == "torch"
    depth, _ = renderer.render(planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]]), SMALL_CAMERA)
    assert depth.is_cuda


def _image_min(depth, cam):
    """cbf.min_depth of finalized images: what the filter reads from a full render."""
    from nerfcbf_drake.safety.cbf import min_depth

    return min_depth(depth.numpy(), cam.depth_max)


def test_simd_and_scalar_kernels_agree():
    """The AVX2 build (8-lane marcher) against the baseline-ISA build: what CPUs without
    AVX2 run."""
    kernel_or_skip()
    if not kernel.simd_available():
        pytest.skip("no AVX2/FMA on this CPU: only the scalar kernel exists")
    renderer = FastDepthRenderer(small_box_map().field, FastRenderConfig(backend="c"))
    cam = cbf_camera_config()
    X = planar_poses_to_X_WC(
        [[-0.8, -0.5, 1.0, 0.4], [0.5, 0.6, 1.3, -2.0], [-1.2, 0.9, 0.7, -0.8]]
    )
    args = (
        renderer._sdf_np,
        renderer._skip_np,
        renderer.march_settings(cam),
        X,
        renderer._rays(cam, "cpu").numpy(),
        1,
    )
    kw = dict(image_shape=cam.shape, tile=4)
    steps_v, steps_s = (np.zeros((3, cam.width * cam.height), np.int32) for _ in range(2))
    d_v, a_v = kernel.render_depth(*args, steps=steps_v, isa="avx2", **kw)
    d_s, a_s = kernel.render_depth(*args, steps=steps_s, isa="scalar", **kw)
    assert np.isfinite(d_v).mean() > 0.9  # The box room fills these views.
    np.testing.assert_array_equal(np.isfinite(d_v), np.isfinite(d_s))
    # Same algorithm; only the vectorised exp / log (and, in the baseline build, the lack of
    # fused multiply-adds) round differently. Where that rounding moves a ray's last step
    # across the stopping rule (transmittance below MIN_TRANSMITTANCE), its opacity changes
    # by at most that transmittance and its depth by a fraction of a step: a few such rays
    # per thousand. Every other ray agrees to 2e-4 m and 1e-4 opacity.
    da = np.abs(a_v - a_s)
    moved = da > 1e-4
    assert moved.mean() < 1e-3, moved.mean()
    assert da.max() <= MIN_TRANSMITTANCE + 1e-6, da.max()
    np.testing.assert_allclose(d_v[~moved], d_s[~moved], atol=2e-4, rtol=0)
    np.testing.assert_allclose(d_v[moved], d_s[moved], atol=5e-3, rtol=0)
    assert np.abs(steps_v - steps_s).max() <= 1


@pytest.mark.parametrize("simd", [False, True])
def test_min_depth_query_equals_the_minimum_of_the_full_image(simd, monkeypatch):
    """The branch-and-bound minimum must be exactly the full image's minimum, inf and 0 cases
    included, while rendering fewer rays."""
    kernel_or_skip()
    if simd and not kernel.simd_available():
        pytest.skip("no AVX2/FMA on this CPU")
    field = small_box_map().field
    renderer = FastDepthRenderer(field, FastRenderConfig(backend="c"))
    # A 2 cm near range, so that the view 4 mm from the wall (1.6 cm expected depth) reads 0.
    cam = dataclasses.replace(cbf_camera_config(), depth_min=0.02).validate()
    rng = np.random.default_rng(3)
    poses = np.c_[
        rng.uniform(-1.3, 1.3, (30, 2)), rng.uniform(0.4, 1.6, 30), rng.uniform(-np.pi, np.pi, 30)
    ]
    lo, hi = (np.asarray(b, float) for b in field.bounds())
    near = planar_poses_to_X_WC([[hi[0] - 0.3, 0.0, 1.0, 0.0]])
    wall = _image_min(renderer.render(near, cam)[0], cam)[0]  # The +x wall, straight ahead.
    poses = np.r_[
        poses,
        [
            [hi[0] - 0.3 + wall - 0.05, 0.0, 1.0, 0.0],  # 5 cm from the wall.
            [hi[0] + 0.6, 0.0, 1.0, 0.0],  # Outside the map, looking out.
            [hi[0] - 0.3 + wall - 0.004, 0.0, 1.0, 0.0],
        ],
    ]  # < depth_min: 0.
    X = planar_poses_to_X_WC(poses)
    # The renderer picks its kernel from the environment; the direct call below is explicit.
    if simd:
        monkeypatch.delenv("NERFCBF_SCALAR_KERNEL", raising=False)
    else:
        monkeypatch.setenv("NERFCBF_SCALAR_KERNEL", "1")
    full, _ = renderer.render(X, cam)
    expected = _image_min(full, cam)
    got = renderer.render_min_depth(X, cam)
    _, rays = kernel.render_min_depth(
        renderer._sdf_np,
        renderer._skip_np,
        renderer.march_settings(cam),
        X,
        renderer._rays(cam, "cpu").numpy(),
        1,
        cam.shape,
        4,
        cam.depth_min,
        cam.depth_max,
        0.5,
        isa="avx2" if simd else "scalar",
    )
    np.testing.assert_array_equal(got, expected.astype(np.float32).astype(np.float64))
    assert 0.02 < expected[-3] < 0.08, expected[-3]
    assert expected[-2] == cam.depth_max and expected[-1] == 0.0
    assert rays.mean() < 0.8 * cam.width * cam.height  # It did prune.


def test_predictor_min_depth_matches_its_images():
    from nerfcbf_drake.nerf.predictor import NerfPredictor

    predictor = NerfPredictor(small_box_map(), cbf_camera_config())
    X = planar_poses_to_X_WC([[-0.5, 0.2, 1.0, 0.3], [0.4, -0.6, 0.9, 2.5]])
    np.testing.assert_array_equal(
        predictor.predict_min_depth(X),
        _image_min(torch.from_numpy(predictor.predict_depth(X)), predictor.camera_config),
    )
    assert predictor.predict_min_depth(np.zeros((0, 4, 4))).shape == (0,)


def test_min_depth_on_the_torch_backend():
    """The torch (CUDA) path takes the minimum of whole images; it must agree with the C
    kernel's branch and bound to the backends' usual tolerance."""
    field = small_box_map().field
    cam = SMALL_CAMERA  # The torch marcher is slow on CPU; a small image keeps this quick.
    X = planar_poses_to_X_WC(
        [[-0.5, 0.2, 1.0, 0.3], [0.4, -0.6, 0.9, 2.5], [3.0, 0.0, 1.0, 0.0]]
    )  # The last one looks out of the map.
    torch_min = FastDepthRenderer(field, FastRenderConfig(backend="torch")).render_min_depth(X, cam)
    assert torch_min.shape == (3,) and torch_min[2] == cam.depth_max
    if "c" in _backends():
        c_min = FastDepthRenderer(field, FastRenderConfig(backend="c")).render_min_depth(X, cam)
        np.testing.assert_allclose(torch_min, c_min, atol=2e-3)
