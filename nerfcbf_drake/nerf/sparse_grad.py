"""Sparse gradients for the dense vertex grids of the field during training.

A training batch (1024 rays x 20 samples) touches a few percent of the grid's vertices, but
autograd's gradient of `grid_sample` is a dense tensor the size of the whole grid, and its
scatter is slow on the CPU (~18 ns per corner and channel): with the dense gradient's
zeroing and `LazyAdam`'s scan for non-zeros, most of a refinement step's time, more the
larger the scene (measured in `bench/bench_map_step.py`, docs/nerf_map.md).

Within `collecting(sink)`, the field's lookups of its own grid parameters (`SdfGridField`
`_sample` and `sdf_at_vertices`) add their gradient into the sink's persistent accumulator
instead (`GridGradient`, C kernel: zero except at the vertices it lists), and
`LazyAdam.step(sink)` updates just those vertices' non-zero entries and clears them. The
forward pass is the same `grid_sample` call, so the loss is bit-for-bit the dense path's;
the gradient in the sample points (colour is looked up where the SDF puts the surface) flows
as usual. The active sink is per thread: a mapping thread's sink never captures the
tracker's or the predictor's lookups. CPU only, with the compiled kernel (`available`).
"""

import contextlib
import threading
from typing import Iterator, Optional

import numpy as np
import torch
import torch.nn.functional as F

from nerfcbf_drake.nerf import kernel

_active = threading.local()


def available(device: str | torch.device) -> bool:
    """Whether sparse gradients can be used for grids on `device`."""
    return torch.device(device).type == "cpu" and kernel.has_sparse_grad()


class GridGradient:
    """The accumulated gradient of one (1, C, nz, ny, nx) grid parameter: a float32 array of
    its shape, zero except at the `count` vertices listed in `touched` (each once, flagged in
    `mark`). Memory: 4 C + 5 bytes per vertex, allocated once."""

    def __init__(self, param: torch.Tensor):
        shape = tuple(param.shape[1:])
        self.grad = np.zeros(shape, np.float32)
        self.mark = np.zeros(shape[1:], np.uint8)
        self.touched = np.empty(int(np.prod(shape[1:])), np.int32)
        self.count = 0

    def vertices(self) -> np.ndarray:
        """The flat indices of the vertices holding gradient (a copy)."""
        return self.touched[: self.count].copy()

    def dense(self) -> np.ndarray:
        """The gradient as a (C, nz*ny*nx) array (a copy)."""
        return self.grad.reshape(self.grad.shape[0], -1).copy()

    def clear(self) -> None:
        """Zeroes what was accumulated (without an optimiser step)."""
        v = self.touched[: self.count]
        self.grad.reshape(self.grad.shape[0], -1)[:, v] = 0.0
        self.mark.reshape(-1)[v] = 0
        self.count = 0


class GradSink:
    """Per grid parameter, its `GridGradient` (made on first use; keep one sink per trainer so
    the accumulators are allocated once)."""

    def __init__(self) -> None:
        self._grads: dict[int, tuple[torch.Tensor, GridGradient]] = {}

    def gradient(self, param: torch.Tensor, create: bool = True) -> Optional[GridGradient]:
        entry = self._grads.get(id(param))
        if entry is None or entry[0] is not param:
            if not create:
                return None
            entry = (param, GridGradient(param))
            self._grads[id(param)] = entry
        return entry[1]

    def forget(self, param: torch.Tensor) -> None:
        """Drops `param`'s accumulator (a parameter replaced by a larger one: a block field's
        grown pool)."""
        entry = self._grads.get(id(param))
        if entry is not None and entry[0] is param:
            del self._grads[id(param)]

    def pending(self, param: torch.Tensor) -> int:
        """Vertices of `param` holding gradient now."""
        grad = self.gradient(param, create=False)
        return 0 if grad is None else grad.count

    def clear(self) -> None:
        for _, grad in self._grads.values():
            grad.clear()


@contextlib.contextmanager
def collecting(sink: Optional[GradSink]) -> Iterator[Optional[GradSink]]:
    """Within: this thread's lookups of grid parameters add their gradient to `sink` (None:
    autograd's dense gradients, as outside)."""
    previous = getattr(_active, "sink", None)
    _active.sink = sink
    try:
        yield sink
    finally:
        _active.sink = previous


def active_sink() -> Optional[GradSink]:
    """This thread's sink, or None."""
    return getattr(_active, "sink", None)


def _numpy(t):
    return t.detach().contiguous().numpy()


class _SampleSparse(torch.autograd.Function):
    """grid_sample (trilinear, border, align_corners) whose grid gradient goes to a sink."""

    @staticmethod
    def forward(ctx, grid, g, sink):
        ctx.save_for_backward(g)
        ctx.grid, ctx.sink = grid, sink
        return F.grid_sample(
            grid.detach(), g, mode="bilinear", padding_mode="border", align_corners=True
        )

    @staticmethod
    def backward(ctx, grad_out):
        (g,) = ctx.saved_tensors
        grid, acc = ctx.grid, ctx.sink.gradient(ctx.grid)
        channels = grid.shape[1]
        points = _numpy(g.reshape(-1, 3))
        go = np.ascontiguousarray(_numpy(grad_out).reshape(channels, -1).T)
        # The gradient in g (where it is wanted) needs the grid's values at the corners.
        out = np.empty_like(points) if ctx.needs_input_grad[1] else None
        acc.count = kernel.grid_scatter(
            acc.grad,
            acc.mark,
            acc.touched,
            acc.count,
            points,
            go,
            None if out is None else _numpy(grid[0]),
            out,
        )
        return None, None if out is None else torch.from_numpy(out).reshape(g.shape), None


class _GatherSparse(torch.autograd.Function):
    """Values (M, C) of a (1, C, nz, ny, nx) grid at flat vertex indices; the grid's gradient
    goes to a sink."""

    @staticmethod
    def forward(ctx, grid, index, sink):
        ctx.save_for_backward(index)
        ctx.grid, ctx.sink = grid, sink
        return grid.detach().reshape(grid.shape[1], -1)[:, index].t()

    @staticmethod
    def backward(ctx, grad_out):
        (index,) = ctx.saved_tensors
        acc = ctx.sink.gradient(ctx.grid)
        acc.count = kernel.index_scatter(
            acc.grad,
            acc.mark,
            acc.touched,
            acc.count,
            _numpy(index),
            np.ascontiguousarray(_numpy(grad_out)),
        )
        return None, None, None


def sample(grid: torch.Tensor, g: torch.Tensor, sink: GradSink) -> torch.Tensor:
    """`F.grid_sample(grid, g, bilinear, border, align_corners=True)` with the gradient of
    `grid` added to `sink` (the gradient in `g` flows as usual)."""
    return _SampleSparse.apply(grid, g, sink)


def gather(grid: torch.Tensor, index: torch.Tensor, sink: GradSink) -> torch.Tensor:
    """grid's values (M, C) at flat vertex indices (M,), the gradient added to `sink`."""
    return _GatherSparse.apply(grid, index, sink)
