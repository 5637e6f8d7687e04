"""The compiled render kernel: argument checks, CPU dispatch, the missing-extension fallback.

Without the extension these tests skip, unless NERFCBF_REQUIRE_KERNEL=1 (CI), where they fail.
"""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import kernel_or_skip

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, planar_poses_to_X_WC

ROOT = Path(__file__).resolve().parent.parent
CAMERA = PinholeCameraConfig(width=40, height=24, fx=20.0, fy=20.0, cx=19.95, cy=11.95)
WALL_X = 1.37  # m


def _wall_renderer(tile=4):
    """A renderer of the wall x = WALL_X in a 4 x 3 x 2.5 m grid."""
    field = SdfGridField([-2.0, -1.5, 0.0], [2.0, 1.5, 2.5], FieldConfig())
    with torch.no_grad():
        t = field.config.truncation
        field.sdf.copy_((WALL_X - field.vertex_points()[..., 0]).clamp(-t, t)[None, None])
    return FastDepthRenderer(field, FastRenderConfig(backend="c", tile=tile))


@pytest.fixture(scope="module")
def job():
    """Valid arguments of _nskernel.render_depth for two poses at the wall."""
    kernel_or_skip()
    r = _wall_renderer()
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0], [0.0, 0.1, 1.2, 0.5]])
    n, p = len(X), CAMERA.width * CAMERA.height
    return dict(
        sdf=r._sdf_np,
        skip=r._skip_np,
        settings=r.march_settings(CAMERA),
        poses=X,
        rays=r._rays(CAMERA, "cpu").numpy(),
        width=CAMERA.width,
        height=CAMERA.height,
        tile=4,
        bundles=r._bundles(CAMERA),
        out_depth=np.empty((n, p), np.float32),
        out_acc=np.empty((n, p), np.float32),
    )


def test_valid_arguments_render_the_wall(job):
    kernel._nskernel.render_depth(**job)
    d = job["out_depth"][0].reshape(CAMERA.shape)
    # The centre pixel looks straight at the wall from x = 0: depth WALL_X.
    assert abs(d[CAMERA.height // 2, CAMERA.width // 2] - WALL_X) < 1e-3


@pytest.mark.parametrize(
    "name, value, error, words",
    [
        ("sdf", lambda j: j["sdf"].astype(np.float64), TypeError, ["sdf", "float32", "float64"]),
        ("sdf", lambda j: j["sdf"][0], ValueError, ["sdf", "3 dimensions"]),
        ("sdf", lambda j: [1.0, 2.0], TypeError, ["sdf", "float32 array", "list"]),
        ("skip", lambda j: j["skip"][:-1], ValueError, ["skip", "shape", "expected"]),
        ("skip", lambda j: j["skip"].astype(np.int32), TypeError, ["skip", "uint8", "int32"]),
        ("poses", lambda j: np.asfortranarray(j["poses"]), ValueError, ["poses", "C-contiguous"]),
        (
            "poses",
            lambda j: np.ascontiguousarray(j["poses"][:, :3]),
            ValueError,
            ["poses", "(any, 4, 4)"],
        ),
        ("rays", lambda j: j["rays"][:-1], ValueError, ["rays", "width * height"]),
        ("bundles", lambda j: j["bundles"][:-1], ValueError, ["bundles", "tile"]),
        (
            "out_depth",
            lambda j: np.empty((3, j["rays"].shape[0]), np.float32),
            ValueError,
            ["out_depth", "shape"],
        ),
        (
            "out_acc",
            lambda j: np.broadcast_to(np.float32(0), j["out_acc"].shape),
            ValueError,
            ["out_acc"],
        ),
        (
            "settings",
            lambda j: dataclasses.replace(j["settings"], beta=float("nan")),
            ValueError,
            ["settings.beta", "finite"],
        ),
        (
            "settings",
            lambda j: dataclasses.replace(j["settings"], band_step=0.0),
            ValueError,
            ["settings.band_step", "> 0"],
        ),
        (
            "settings",
            lambda j: dataclasses.replace(j["settings"], min_transmittance=2.0),
            ValueError,
            ["min_transmittance", "[0, 1]"],
        ),
        (
            "settings",
            lambda j: dataclasses.replace(j["settings"], origin=(0.0, 0.0)),
            TypeError,
            ["settings.origin", "3 numbers"],
        ),
        ("settings", lambda j: [0.0] * 14, TypeError, ["MarchSettings"]),
        ("width", lambda j: 0, ValueError, ["width", ">= 1"]),
        ("end", lambda j: 10**6, ValueError, ["begin <= end"]),
        ("isa", lambda j: "avx512", ValueError, ["isa", "avx512"]),
    ],
)
def test_bad_arguments_raise_clear_errors(job, name, value, error, words):
    args = dict(job, **{name: value(job)})
    with pytest.raises(error) as info:
        kernel._nskernel.render_depth(**args)
    message = str(info.value)
    assert message.startswith("render_depth: ") and "\n" not in message, message
    for w in words:
        assert w in message, (w, message)


def test_read_only_output_is_refused(job):
    out = np.empty_like(job["out_depth"])
    out.flags.writeable = False
    with pytest.raises(ValueError, match="out_depth is written to but is read-only"):
        kernel._nskernel.render_depth(**dict(job, out_depth=out))


def test_other_entry_points_check_their_arguments(job):
    ext = kernel._nskernel
    sdf = np.zeros((4, 5, 6), np.float32)
    fuse = dict(
        origin=(0.0, 0.0, 0.0),
        voxel_size=0.04,
        truncation=0.12,
        max_weight=64.0,
        fx=20.0,
        fy=20.0,
        cx=20.0,
        cy=12.0,
        depth_min=0.1,
    )
    depth, X = np.ones((24, 40), np.float32), np.eye(4)
    with pytest.raises(TypeError, match="missing keyword argument 'depth_min'"):
        ext.fuse_depth(
            sdf, np.zeros_like(sdf), depth, X, **{k: v for k, v in fuse.items() if k != "depth_min"}
        )
    with pytest.raises(ValueError, match=r"weight \(the shape of sdf\) has shape"):
        ext.fuse_depth(sdf, np.zeros((4, 5, 7), np.float32), depth, X, **fuse)
    with pytest.raises(ValueError, match="voxel_size = -1 must be finite and > 0"):
        ext.fuse_depth(sdf, np.zeros_like(sdf), depth, X, **dict(fuse, voxel_size=-1.0))
    with pytest.raises(ValueError, match="X_WC has shape"):
        ext.fuse_depth(sdf, np.zeros_like(sdf), depth, np.eye(3), **fuse)
    with pytest.raises(ValueError, match="cap must be in"):
        ext.chessboard_distance(np.zeros((3, 3, 3), np.uint8), 0, np.zeros((3, 3, 3), np.uint8))
    args = {
        k: job[k]
        for k in ("sdf", "skip", "settings", "poses", "rays", "width", "height", "tile", "bundles")
    }
    mins = np.empty(len(job["poses"]), np.float32)
    with pytest.raises(ValueError, match="out_min has shape"):
        ext.render_min_depth(
            **args, depth_min=0.1, depth_max=3.0, hit_opacity=0.5, out_min=mins[:1]
        )
    with pytest.raises(ValueError, match="depth_max = 0.05 must be finite and >= 0.1"):
        ext.render_min_depth(**args, depth_min=0.1, depth_max=0.05, hit_opacity=0.5, out_min=mins)
    with pytest.raises(TypeError, match="out_rays must be a int64 array, got int32"):
        ext.render_min_depth(
            **args,
            depth_min=0.1,
            depth_max=3.0,
            hit_opacity=0.5,
            out_min=mins,
            out_rays=np.zeros(len(mins), np.int32),
        )


@pytest.mark.parametrize(
    "shape", [(1, 1, 1), (1, 5, 1), (3, 1, 7), (6, 7, 8), (20, 17, 31), (2, 40, 3)]
)
def test_chessboard_distance_equals_the_dilation_reference(shape):
    """The row-wise scan against repeated 3x3x3 dilations (the torch skip-grid path), on
    random grids: empty, sparse and dense, caps 1 to 60, thin and flat shapes."""
    kernel_or_skip()
    import torch.nn.functional as F

    def dilation(active, cap):
        reached = torch.from_numpy(active.astype(np.float32))[None, None]
        dist = torch.full_like(reached, float(cap))
        dist[reached > 0] = 0.0
        for k in range(1, cap):
            reached = F.max_pool3d(reached, 3, 1, 1)
            dist[(reached > 0) & (dist == cap)] = float(k)
        return dist[0, 0].numpy().astype(np.uint8)

    rng = np.random.default_rng(sum(shape))
    for p in (0.0, 0.002, 0.03, 0.3):
        for cap in (1, 3, 24, 60):
            active = rng.random(shape) < p
            np.testing.assert_array_equal(
                kernel.chessboard_distance(active, cap),
                dilation(active, cap),
                err_msg=f"p={p} cap={cap}",
            )


def test_kernel_info_names_the_active_path(monkeypatch):
    kernel_or_skip()
    monkeypatch.delenv("NERFCBF_SCALAR_KERNEL", raising=False)
    info = kernel.kernel_info()
    assert info["available"] and "scalar" in info["compiled"]
    assert info["isa"] == ("avx2" if info["cpu_avx2_fma"] else "scalar")
    assert kernel.simd_available() == info["cpu_avx2_fma"]
    monkeypatch.setenv("NERFCBF_SCALAR_KERNEL", "1")
    assert kernel.kernel_info()["isa"] == "scalar"


def test_forcing_scalar_runs_the_other_build():
    """isa='scalar' and isa='avx2' are two builds: both render the wall, and they round
    differently (the vector exp / log, and fused multiply-adds)."""
    kernel_or_skip()
    if not kernel.simd_available():
        with pytest.raises(ValueError, match="no AVX2"):
            kernel.render_depth(*_wall_args(), isa="avx2")
        pytest.skip("no AVX2/FMA on this CPU: only the scalar build runs here")
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0], [0.0, 0.1, 1.2, 0.5]])
    args = _wall_args(X)
    d_v, a_v = kernel.render_depth(*args, isa="avx2", image_shape=CAMERA.shape)
    d_s, a_s = kernel.render_depth(*args, isa="scalar", image_shape=CAMERA.shape)
    hit = np.isfinite(d_v)
    assert hit.mean() > 0.5 and np.array_equal(hit, np.isfinite(d_s))
    np.testing.assert_allclose(d_v[hit], d_s[hit], atol=2e-4)
    assert not np.array_equal(a_v, a_s)


def _wall_args(X=None):
    r = _wall_renderer(tile=1)
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]]) if X is None else X
    return (r._sdf_np, r._skip_np, r.march_settings(CAMERA), X, r._rays(CAMERA, "cpu").numpy())


def test_fusion_builds_agree():
    """TSDF fusion of one frame, AVX2 and baseline builds: the same running mean."""
    kernel_or_skip()
    isas = ["scalar"] + (["avx2"] if kernel.simd_available() else [])
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.3]])[0]
    depth = np.full(CAMERA.shape, 0.5, np.float32)  # A surface inside the grid.
    depth[:, :5] = np.inf  # Invalid pixels are skipped.
    grids = []
    for isa in isas:
        sdf = np.ones((40, 40, 40), np.float32)
        weight = np.zeros_like(sdf)
        kernel.fuse_depth(
            sdf,
            weight,
            depth,
            X,
            origin=(-0.8, -0.8, 0.2),
            voxel_size=0.04,
            truncation=0.12,
            max_weight=64.0,
            fx=CAMERA.fx,
            fy=CAMERA.fy,
            cx=CAMERA.cx,
            cy=CAMERA.cy,
            depth_min=CAMERA.depth_min,
            isa=isa,
        )
        seen = weight > 0
        assert 1000 < seen.sum() < weight.size
        assert np.abs(sdf[seen]).max() <= 0.12 + 1e-6 and (sdf[seen] < 0).any()
        grids.append((sdf, weight))
    for sdf, weight in grids[1:]:
        np.testing.assert_array_equal(weight > 0, grids[0][1] > 0)
        np.testing.assert_allclose(sdf, grids[0][0], atol=1e-6)


def test_no_return_pixels_are_free_up_to_free_depth_when_asked(monkeypatch):
    """free_depth > 0: a pixel with no return (+inf) carves free space (+truncation) up to that
    z-depth and no farther, in both builds and the torch fusion; 0 (the default) and pixels
    nearer than depth_min (0) give no evidence."""
    from nerfcbf_drake.nerf import train

    kernel_or_skip()
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]])  # Looking along +x from x = 0.
    depth = np.full((1,) + CAMERA.shape, np.inf, np.float32)
    depth[:, :, :4] = 0.0  # Too near: no evidence either way.
    config = FieldConfig(voxel_size=0.1, color_voxel_size=0.2, padding=0.0)

    def fuse(isa, free_depth):
        field = SdfGridField([-1.0, -3.0, -1.0], [5.0, 3.0, 3.0], config)
        field.sdf.data.fill_(-0.05)
        if isa == "torch":
            with monkeypatch.context() as m:
                m.setattr(train.kernel, "available", lambda: False)
                w = train.fuse_frames(field, depth, X, CAMERA, free_depth=free_depth)
        else:
            w = torch.zeros_like(field.sdf.data[0, 0])
            kernel.fuse_depth(
                field.sdf.data[0, 0].numpy(),
                w.numpy(),
                depth[0],
                X[0],
                origin=tuple(field.origin.numpy().astype(float)),
                voxel_size=0.1,
                truncation=config.truncation,
                max_weight=64.0,
                fx=CAMERA.fx,
                fy=CAMERA.fy,
                cx=CAMERA.cx,
                cy=CAMERA.cy,
                depth_min=CAMERA.depth_min,
                free_depth=free_depth,
                isa=isa,
            )
        return field.sdf.data[0, 0], w, field.vertex_points()[..., 0]

    isas = ["scalar", "torch"] + (["avx2"] if kernel.simd_available() else [])
    for isa in isas:
        sdf_off, w_off, _ = fuse(isa, 0.0)
        assert not (w_off > 0).any() and (sdf_off == -0.05).all(), isa
    seen_scalar = None
    for isa in isas:
        sdf, w, x = fuse(isa, 2.0)
        seen = w > 0
        np.testing.assert_allclose(sdf[seen].numpy(), config.truncation, err_msg=isa)
        assert (x[seen] <= 2.0 + 1e-6).all() and (x[seen] > 1.8).any(), isa
        assert (sdf[~seen] == -0.05).all(), isa
        seen_scalar = seen if seen_scalar is None else seen_scalar
        np.testing.assert_array_equal(seen.numpy(), seen_scalar.numpy(), err_msg=isa)
    with pytest.raises(ValueError, match="free_depth"):
        kernel.fuse_depth(
            np.zeros((2, 2, 2), np.float32),
            np.zeros((2, 2, 2), np.float32),
            depth[0],
            X[0],
            origin=(0.0, 0.0, 0.0),
            voxel_size=0.1,
            truncation=0.1,
            max_weight=1.0,
            fx=1.0,
            fy=1.0,
            cx=0.0,
            cy=0.0,
            depth_min=0.01,
            free_depth=-1.0,
        )


def _python(code, **env):
    return subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **env},
    )


@pytest.mark.slow
def test_missing_extension_warns_once_and_falls_back():
    """Without the extension the renderer runs on torch and says so, once, as a WARNING."""
    code = (
        "import sys; sys.modules['nerfcbf_drake.nerf._nskernel'] = None\n"  # import fails
        "from tests.test_nerf_kernel import _wall_renderer, CAMERA\n"
        "from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC\n"
        "from nerfcbf_drake.nerf import kernel\n"
        "from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer\n"
        "r = FastDepthRenderer(_wall_renderer().field)\n"
        "X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]])\n"
        "d, _ = r.render(X, CAMERA); r.render_min_depth(X, CAMERA)\n"
        "print(r.backend, kernel.kernel_info()['available'], float(d[0, 12, 20]))\n"
    )
    out = _python(code, PYTHONPATH=str(ROOT / "tests") + os.pathsep + str(ROOT))
    assert out.returncode == 0, out.stderr
    backend, ok, centre = out.stdout.split()
    assert backend == "torch" and ok == "False" and abs(float(centre) - WALL_X) < 1e-3
    warnings = [s for s in out.stderr.splitlines() if "render kernel unavailable" in s]
    assert len(warnings) == 1, out.stderr
    assert "not built" in warnings[0] and "18x slower" in warnings[0]
    assert "10 Hz" in warnings[0] and "build_ext --inplace" in warnings[0]


@pytest.mark.slow
def test_kernel_loads_without_a_compiler_on_path():
    """Nothing is compiled at run time: with PATH pointing nowhere the kernel still renders."""
    kernel_or_skip()
    code = (
        "import shutil; assert shutil.which('gcc') is None and shutil.which('cc') is None\n"
        "from nerfcbf_drake.nerf import kernel\n"
        "from tests.test_nerf_kernel import _wall_args\n"
        "d, _ = kernel.render_depth(*_wall_args(), image_shape=(24, 40))\n"
        "print(kernel.kernel_info()['available'], float(d[0, 12 * 40 + 20]))\n"
    )
    out = _python(
        code, PATH="/nonexistent", CC="", PYTHONPATH=str(ROOT / "tests") + os.pathsep + str(ROOT)
    )
    assert out.returncode == 0, out.stderr
    ok, centre = out.stdout.split()
    assert ok == "True" and abs(float(centre) - WALL_X) < 1e-3


def test_no_return_pixels_open_only_unseen_vertices_when_asked(monkeypatch):
    """free_unseen_only: a no-return pixel is free-space evidence only for vertices of weight
    0; vertices something observed keep their value and weight, in both builds and torch."""
    from nerfcbf_drake.nerf import train

    kernel_or_skip()
    X = planar_poses_to_X_WC([[0.0, 0.0, 1.0, 0.0]])
    depth = np.full((1,) + CAMERA.shape, np.inf, np.float32)
    config = FieldConfig(voxel_size=0.1, color_voxel_size=0.2, padding=0.0)

    def fuse(isa):
        field = SdfGridField([-1.0, -3.0, -1.0], [5.0, 3.0, 3.0], config)
        field.sdf.data.fill_(-0.05)
        x = field.vertex_points()[..., 0]
        w = torch.where(x < 1.0, 3.0, 0.0)  # Observed before: the first 2 m ahead.
        if isa == "torch":
            with monkeypatch.context() as m:
                m.setattr(train.kernel, "available", lambda: False)
                w = train.fuse_frames(
                    field, depth, X, CAMERA, weights=w, free_depth=2.0, free_unseen_only=True
                )
        else:
            kernel.fuse_depth(
                field.sdf.data[0, 0].numpy(),
                w.numpy(),
                depth[0],
                X[0],
                origin=tuple(field.origin.numpy().astype(float)),
                voxel_size=0.1,
                truncation=config.truncation,
                max_weight=64.0,
                fx=CAMERA.fx,
                fy=CAMERA.fy,
                cx=CAMERA.cx,
                cy=CAMERA.cy,
                depth_min=CAMERA.depth_min,
                free_depth=2.0,
                free_unseen_only=True,
                isa=isa,
            )
        return field.sdf.data[0, 0], w, x

    isas = ["scalar", "torch"] + (["avx2"] if kernel.simd_available() else [])
    first = None
    for isa in isas:
        sdf, w, x = fuse(isa)
        before = x < 1.0
        assert (w[before] == 3.0).all() and (sdf[before] == -0.05).all(), isa
        opened = (w > 0) & ~before
        assert opened.any() and (x[opened] <= 2.0 + 1e-6).all(), isa
        np.testing.assert_allclose(sdf[opened].numpy(), config.truncation, err_msg=isa)
        first = opened if first is None else first
        np.testing.assert_array_equal(opened.numpy(), first.numpy(), err_msg=isa)
