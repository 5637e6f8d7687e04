"""Sparse grid gradients (`nerf.sparse_grad`, C kernel) against autograd's dense ones."""

import copy
import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import kernel_or_skip

from nerfcbf_drake.nerf import kernel, sparse_grad
from nerfcbf_drake.nerf.train import LazyAdam


@pytest.fixture(autouse=True)
def _kernel():
    kernel_or_skip()


@pytest.mark.parametrize("channels", [1, 8])
def test_accumulated_gradient_equals_grid_sample_gradient(channels):
    gen = torch.Generator().manual_seed(0)
    grid = torch.randn(1, channels, 5, 6, 7, generator=gen, requires_grad=True)
    # Inside, outside (border padding), and exactly on the far faces and corners.
    g = torch.rand(1, 1, 1, 300, 3, generator=gen) * 2.6 - 1.3
    g[0, 0, 0, :4] = torch.tensor(
        [[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [1.0, 0.3, -1.0], [0.0, 1.0, 0.5]]
    )
    g.requires_grad_(True)
    weight = torch.randn(1, channels, 1, 1, 300, generator=gen)
    dense = F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True)
    (dense * weight).sum().backward()
    dense_g, g.grad = g.grad, None
    sink = sparse_grad.GradSink()
    out = sparse_grad.sample(grid, g, sink)
    np.testing.assert_array_equal(out.detach().numpy(), dense.detach().numpy())
    (out * weight).sum().backward()
    acc = sink.gradient(grid)
    np.testing.assert_allclose(
        acc.dense(), grid.grad.reshape(channels, -1).numpy(), atol=1e-5, rtol=1e-5
    )
    # The points' gradient (zero along a clipped axis) as grid_sample's.
    np.testing.assert_allclose(g.grad.numpy(), dense_g.numpy(), atol=1e-4, rtol=1e-5)
    assert float(dense_g.abs().sum()) > 0
    # Every vertex with gradient is listed, once; nothing else holds any.
    listed = acc.vertices()
    assert len(set(listed.tolist())) == len(listed)
    rest = np.ones(acc.dense().shape[1], bool)
    rest[listed] = False
    assert not acc.dense()[:, rest].any()
    assert set(np.flatnonzero(grid.grad.reshape(channels, -1).abs().sum(0))) <= set(listed)
    acc.clear()
    assert acc.count == 0 and not acc.grad.any() and not acc.mark.any()


def test_gather_adds_repeated_indices():
    grid = torch.arange(24.0).reshape(1, 1, 2, 3, 4).requires_grad_(True)
    sink = sparse_grad.GradSink()
    index = torch.tensor([5, 5, 0, 23])
    values = sparse_grad.gather(grid, index, sink)
    np.testing.assert_array_equal(values[:, 0].detach().numpy(), [5.0, 5.0, 0.0, 23.0])
    (values[:, 0] * torch.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    assert grid.grad is None  # Nothing dense.
    acc = sink.gradient(grid)
    assert sorted(acc.vertices().tolist()) == [0, 5, 23]
    np.testing.assert_array_equal(acc.dense()[0, [0, 5, 23]], [3.0, 3.0, 4.0])


def test_kernel_rejects_bad_counts_and_indices_by_name():
    grad = np.zeros((1, 2, 2, 2), np.float32)
    mark, touched = np.zeros((2, 2, 2), np.uint8), np.zeros(8, np.int32)
    with pytest.raises(ValueError, match="count = 9 must be in"):
        kernel.grid_scatter(
            grad, mark, touched, 9, np.zeros((1, 3), np.float32), np.zeros((1, 1), np.float32)
        )
    with pytest.raises(ValueError, match=r"index\[1\] = 8 is outside"):
        kernel.index_scatter(grad, mark, touched, 0, [0, 8], np.zeros((2, 1), np.float32))
    with pytest.raises(ValueError, match="grad_out"):
        kernel.grid_scatter(
            grad, mark, touched, 0, np.zeros((2, 3), np.float32), np.zeros((1, 1), np.float32)
        )
    # A non-finite coordinate adds nothing (and no gradient in it).
    out = np.full((1, 3), 7.0, np.float32)
    count = kernel.grid_scatter(
        grad,
        mark,
        touched,
        0,
        np.full((1, 3), np.nan, np.float32),
        np.ones((1, 1), np.float32),
        grad[0:1] * 0,
        out,
    )
    assert count == 0 and not grad.any() and not out.any()


def _field():
    from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField

    field = SdfGridField(
        np.array([0.0, 0.0, 0.0]),
        np.array([0.6, 0.5, 0.4]),
        FieldConfig(voxel_size=0.05, color_voxel_size=0.1),
    )
    with torch.no_grad():
        gen = torch.Generator().manual_seed(1)
        field.sdf.copy_(torch.rand(field.sdf.shape, generator=gen) * 0.2 - 0.1)
    return field


def test_field_lookups_go_to_the_sink_only_within_collecting():
    field = _field()
    pts = torch.rand(50, 3) * 0.5
    sink = sparse_grad.GradSink()
    with sparse_grad.collecting(sink):
        field.query_sdf(pts).sum().backward()
        # A gradient in the points too (tracking's kind).
        p = pts.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(field.query_sdf(p).sum(), p)
    assert field.sdf.grad is None and sink.pending(field.sdf) > 0
    sparse = sink.gradient(field.sdf).dense()
    p = pts.clone().requires_grad_(True)
    (dense_grad,) = torch.autograd.grad(field.query_sdf(p).sum(), p)
    np.testing.assert_allclose(grad.numpy(), dense_grad.numpy(), atol=1e-4, rtol=1e-5)
    assert float(dense_grad.abs().sum()) > 0
    # Outside `collecting`: dense gradients (two lookups inside: twice the gradient).
    field.query_sdf(pts).sum().backward()
    np.testing.assert_allclose(sparse, 2 * field.sdf.grad.reshape(1, -1).numpy(), atol=1e-5)


def test_a_sink_is_per_thread():
    field = _field()
    sink = sparse_grad.GradSink()
    seen = {}

    def other():
        seen["sink"] = sparse_grad.active_sink()
        field.query_sdf(torch.rand(10, 3) * 0.4).sum().backward()

    with sparse_grad.collecting(sink):
        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert seen["sink"] is None
    assert sink.pending(field.sdf) == 0 and field.sdf.grad is not None  # That one went dense.


def test_lazy_adam_on_the_sink_takes_the_dense_step():
    gen = torch.Generator().manual_seed(2)
    a = torch.randn(1, 3, 4, 5, 6, generator=gen, requires_grad=True)
    b = a.detach().clone().requires_grad_(True)
    start = a.detach().clone()
    clip = (-1.5, 1.5)
    opt_a, opt_b = LazyAdam([a], 0.1, clip=clip), LazyAdam([b], 0.1, clip=clip)
    sink = sparse_grad.GradSink()
    for _ in range(3):
        g = torch.rand(1, 1, 1, 40, 3, generator=gen) * 2 - 1
        w = torch.randn(1, 3, 1, 1, 40, generator=gen)
        (F.grid_sample(a, g, align_corners=True, padding_mode="border") * w).sum().backward()
        (sparse_grad.sample(b, g, sink) * w).sum().backward()
        changed_a, changed_b = opt_a.step(), opt_b.step(sink)
        assert changed_a == changed_b > 0
        assert sink.pending(b) == 0  # The step consumed the accumulator...
        assert not sink.gradient(b).grad.any() and not sink.gradient(b).mark.any()
        opt_a.zero_grad()
        # float32 arithmetic in another order: within 1e-5 of steps of lr = 0.1.
        np.testing.assert_allclose(b.detach().numpy(), a.detach().numpy(), atol=1e-5)
        for (ma, va), (mb, vb) in zip(opt_a.state, opt_b.state):
            np.testing.assert_allclose(mb.numpy(), ma.numpy(), atol=1e-6)
            np.testing.assert_allclose(vb.numpy(), va.numpy(), atol=1e-6)
    moved = b.detach() != start
    assert 0 < int(moved.sum()) < moved.numel()  # Untouched entries kept their values.
    assert float(b.detach()[moved].abs().max()) <= 1.5  # Each updated entry clipped.
    assert float(start.abs().max()) > 1.5  # (The start had entries beyond it.)


def test_map_trainer_steps_agree_with_the_dense_path():
    """The same refinement steps with sparse and dense gradients: the same losses at the first
    step (the same forward pass) and nearly the same field after five."""
    from box_rooms import small_box_map, small_box_scene

    from nerfcbf_drake.nerf.train import FrameSet, MapTrainer, TrainConfig
    from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
    from nerfcbf_drake.sensing.drake_render import SceneRenderer

    base = small_box_map()
    camera = cbf_camera_config()
    X = planar_poses_to_X_WC(np.array([[-0.8, -0.6, 1.0, 0.6], [0.2, 0.5, 1.1, 2.4]]))
    renderer = SceneRenderer(small_box_scene(), camera)
    frames = FrameSet(renderer.render_depth(X), renderer.render_color(X), X, camera)
    fields, losses = {}, {}
    for sparse in (False, True):
        field = copy.deepcopy(base.field)
        trainer = MapTrainer(
            field, TrainConfig(rays_per_batch=256, sparse_grads=sparse), seeded_ray_samples=True
        )
        assert (trainer.sink is not None) == sparse
        losses[sparse] = [trainer.step(frames) for _ in range(5)]
        fields[sparse] = field
    assert losses[True][0] == losses[False][0]
    for k in losses[True][1]:
        np.testing.assert_allclose(losses[True][-1][k], losses[False][-1][k], rtol=2e-3, atol=1e-7)
    lr = {"sdf": TrainConfig().lr_sdf, "color_grid": TrainConfig().lr_color}
    for name in ("sdf", "color_grid"):
        a, b = getattr(fields[True], name).detach(), getattr(fields[False], name).detach()
        original = getattr(base.field, name).detach()
        # Adam divides by the gradient's magnitude: where a gradient is ~0, summation order
        # alone can change a step, by at most lr per step. Nearly everywhere they agree.
        diff = (a - b).abs()
        moved_sparse, moved_dense = a != original, b != original
        assert float(diff.max()) <= 5 * lr[name]
        assert float((diff[moved_dense] > 0.01 * lr[name]).float().mean()) < 0.01
        assert 0 < int(moved_dense.sum()) < moved_dense.numel()  # A sparse change...
        # (measured: 0.12 % of the moved entries differ by more than 1 % of a step, and 0.2 %
        # moved in one run only: a gradient ~0 in one summation order, exactly 0 in the other.)
        assert int((moved_sparse ^ moved_dense).sum()) <= 0.01 * int(moved_dense.sum())
