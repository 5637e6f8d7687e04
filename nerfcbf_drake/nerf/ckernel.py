"""A small C kernel for the accelerated depth renderer on CPU, compiled on first use.

Pure PyTorch pays a full pass over memory for every elementwise operation, so a ray marcher
that needs ~20 steps per ray over 800k rays (100 candidates at 120x68) cannot fit in a 100 ms
control period on two cores (measured: a trilinear `grid_sample` alone costs ~80 ms per 800k
points). The same algorithm as `FastDepthRenderer._render_torch`, written per ray in C and
split over a small pool of Python threads (ctypes releases the GIL), touches each ray's data
once. The source below is compiled with the system C compiler
into a per-user cache the first time it is needed (under a second); where no compiler exists,
callers fall back to the PyTorch implementation, which gives the same depths.

The kernel is called through ctypes, which releases the GIL for the duration of the call, so a
mapping thread keeps running while the filter renders.
"""

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stddef.h>

/* Trilinear SDF at voxel coordinates (x, y, z); outside the grid reads `outside`. */
static inline float sdf_at(const float *g, int nx, int ny, int nz,
                           float x, float y, float z, float outside) {
  if (!(x >= 0.f && y >= 0.f && z >= 0.f && x <= nx - 1 && y <= ny - 1 && z <= nz - 1))
    return outside;
  int i = (int)x, j = (int)y, k = (int)z;
  if (i > nx - 2) i = nx - 2;
  if (j > ny - 2) j = ny - 2;
  if (k > nz - 2) k = nz - 2;
  float fx = x - i, fy = y - j, fz = z - k;
  size_t sy = (size_t)nx, sz = (size_t)nx * ny;
  const float *p = g + k * sz + j * sy + i;
  float c00 = p[0] + fx * (p[1] - p[0]);
  float c10 = p[sy] + fx * (p[sy + 1] - p[sy]);
  float c01 = p[sz] + fx * (p[sz + 1] - p[sz]);
  float c11 = p[sz + sy] + fx * (p[sz + sy + 1] - p[sz + sy]);
  float c0 = c00 + fy * (c10 - c00);
  float c1 = c01 + fy * (c11 - c01);
  return c0 + fz * (c1 - c0);
}

/* Logistic CDF c = sigmoid(s / beta) and g = s * c - beta * softplus(s / beta), whose
   differences give the centroid of the logistic weight over a segment; one expf, one log1pf. */
static inline void logistic_terms(float s, float beta, float inv_beta, float *c, float *g) {
  float u = s * inv_beta;
  float e = expf(-fabsf(u));
  float inv = 1.f / (1.f + e);
  *c = u >= 0.f ? inv : e * inv;
  *g = s * (*c) - beta * ((u > 0.f ? u : 0.f) + log1pf(e));
}

/* Chessboard (L-inf) distance in cells to the nearest nonzero cell of `active`, capped at
   `cap`: the classic two-pass raster scan over the 26-neighbourhood, exact for this metric. */
void chessboard_distance(const uint8_t *active, int nx, int ny, int nz, int cap,
                         uint8_t *out) {
  size_t sy = (size_t)nx, sz = (size_t)nx * ny, n = sz * nz;
  for (size_t a = 0; a < n; ++a) out[a] = active[a] ? 0 : (uint8_t)cap;
  for (int pass = 0; pass < 2; ++pass) {
    int step = pass == 0 ? 1 : -1;
    int k0 = pass == 0 ? 0 : nz - 1, j0 = pass == 0 ? 0 : ny - 1, i0 = pass == 0 ? 0 : nx - 1;
    for (int k = k0; k >= 0 && k < nz; k += step)
      for (int j = j0; j >= 0 && j < ny; j += step)
        for (int i = i0; i >= 0 && i < nx; i += step) {
          size_t a = k * sz + j * sy + i;
          int best = out[a];
          if (best == 0) continue;
          /* The 13 neighbours that precede this cell in the scan order. */
          for (int dk = -1; dk <= 0; ++dk)
            for (int dj = -1; dj <= 1; ++dj)
              for (int di = -1; di <= 1; ++di) {
                if (dk == 0 && (dj > 0 || (dj == 0 && di >= 0))) continue;
                int kk = k + step * dk, jj = j + step * dj, ii = i + step * di;
                if (kk < 0 || kk >= nz || jj < 0 || jj >= ny || ii < 0 || ii >= nx) continue;
                int v = out[kk * sz + jj * sy + ii] + 1;
                if (v < best) best = v;
              }
          out[a] = (uint8_t)best;
        }
  }
}

/* Projective truncated-SDF fusion of one depth frame into the vertex grid (running mean).
   fp: [0..2] origin, [3] voxel, [4] truncation, [5] max weight, [6] fx, [7] fy, [8] cx,
   [9] cy, [10] depth_min. X: camera pose X_WC, row-major 4x4. Only the vertices inside the
   axis-aligned box of the camera frustum (to the farthest valid depth) are visited. */
void fuse_depth(float *sdf, float *weight, int nx, int ny, int nz, const double *fp,
                int width, int height, const float *depth, const double *X) {
  const double vox = fp[3], trunc = fp[4], max_w = fp[5];
  const double fx = fp[6], fy = fp[7], cx = fp[8], cy = fp[9], dmin = fp[10];
  double far = 0.0;
  for (int a = 0; a < width * height; ++a)
    if (isfinite(depth[a]) && depth[a] > far) far = depth[a];
  if (far <= 0.0) return;
  far += trunc;
  /* Frustum corners in the world -> index box. */
  double lo[3] = {X[3], X[7], X[11]}, hi[3] = {X[3], X[7], X[11]};
  double us[2] = {0.0, (double)width}, vs[2] = {0.0, (double)height};
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2; ++b) {
      double rc[3] = {(us[a] - cx) / fx * far, (vs[b] - cy) / fy * far, far};
      for (int r = 0; r < 3; ++r) {
        double p = X[4 * r + 3] + X[4 * r] * rc[0] + X[4 * r + 1] * rc[1] + X[4 * r + 2] * rc[2];
        if (p < lo[r]) lo[r] = p;
        if (p > hi[r]) hi[r] = p;
      }
    }
  int i0 = (int)floor((lo[0] - fp[0]) / vox), i1 = (int)ceil((hi[0] - fp[0]) / vox);
  int j0 = (int)floor((lo[1] - fp[1]) / vox), j1 = (int)ceil((hi[1] - fp[1]) / vox);
  int k0 = (int)floor((lo[2] - fp[2]) / vox), k1 = (int)ceil((hi[2] - fp[2]) / vox);
  if (i0 < 0) i0 = 0; if (j0 < 0) j0 = 0; if (k0 < 0) k0 = 0;
  if (i1 > nx - 1) i1 = nx - 1; if (j1 > ny - 1) j1 = ny - 1; if (k1 > nz - 1) k1 = nz - 1;
  for (int k = k0; k <= k1; ++k)
    for (int j = j0; j <= j1; ++j)
      for (int i = i0; i <= i1; ++i) {
        double wx = fp[0] + i * vox - X[3], wy = fp[1] + j * vox - X[7];
        double wz = fp[2] + k * vox - X[11];
        /* World -> camera: R^T (p - t). */
        double z = X[2] * wx + X[6] * wy + X[10] * wz;
        if (z <= dmin) continue;
        double x = X[0] * wx + X[4] * wy + X[8] * wz;
        double y = X[1] * wx + X[5] * wy + X[9] * wz;
        int u = (int)floor(fx * x / z + cx), v = (int)floor(fy * y / z + cy);
        if (u < 0 || u >= width || v < 0 || v >= height) continue;
        float d = depth[v * width + u];
        if (!(isfinite(d) && d > 0.f)) continue;
        double phi = d - z;
        if (phi <= -trunc) continue;
        if (phi > trunc) phi = trunc;
        size_t a = ((size_t)k * ny + j) * nx + i;
        /* Behind the surface the evidence fades out linearly: occluded vertices near
           silhouettes would otherwise fatten objects. */
        double wn = phi >= 0.0 ? 1.0 : 1.0 + phi / trunc;
        float w = weight[a];
        sdf[a] = (float)((sdf[a] * w + phi * wn) / (w + wn));
        weight[a] = (float)(w + wn < max_w ? w + wn : max_w);
      }
}

/* params: [0..2] origin, [3] voxel, [4] beta, [5] truncation, [6] t_near, [7] t_far,
           [8] band step (m), [9] step gain, [10] min transmittance, [11] approach margin (m),
           [12] max step in the active region (m), [13] band (m). */
void render_depth(const float *sdf, const uint8_t *skip, int nx, int ny, int nz,
                  const double *params, const double *poses, int n_poses,
                  const float *rays, int n_rays, float *out_depth, float *out_acc,
                  int *out_steps, long r_begin, long r_end) {
  const float ox = (float)params[0], oy = (float)params[1], oz = (float)params[2];
  const float vox = (float)params[3], inv_vox = 1.f / vox;
  const float beta = (float)params[4], inv_beta = 1.f / beta;
  const float trunc = (float)params[5];
  const float t_near = (float)params[6], t_far = (float)params[7];
  const float band_step = (float)params[8], gain = (float)params[9];
  const float t_min = (float)params[10], margin = (float)params[11];
  const float max_step = (float)params[12], band = (float)params[13];
  const int cx = nx - 1, cy = ny - 1, cz = nz - 1;
  const float hi_x = (nx - 1) * vox, hi_y = (ny - 1) * vox, hi_z = (nz - 1) * vox;
  long total = (long)n_poses * n_rays;
  if (r_end > total) r_end = total;
  for (long r = r_begin; r < r_end; ++r) {
    const double *X = poses + 16 * (r / n_rays);
    const float *rc = rays + 3 * (r % n_rays);
    /* Ray in grid coordinates (meters relative to the origin), parametrised by z-depth t. */
    float dx = (float)(X[0] * rc[0] + X[1] * rc[1] + X[2] * rc[2]);
    float dy = (float)(X[4] * rc[0] + X[5] * rc[1] + X[6] * rc[2]);
    float dz = (float)(X[8] * rc[0] + X[9] * rc[1] + X[10] * rc[2]);
    float px = (float)X[3] - ox, py = (float)X[7] - oy, pz = (float)X[11] - oz;
    float dn = sqrtf(dx * dx + dy * dy + dz * dz), inv_dn = 1.f / dn;
    /* Clip to the grid box: outside it the map is empty. */
    float t0 = t_near, t1 = t_far;
    float o3[3] = {px, py, pz}, d3[3] = {dx, dy, dz}, h3[3] = {hi_x, hi_y, hi_z};
    for (int a = 0; a < 3; ++a) {
      if (fabsf(d3[a]) < 1e-12f) {
        if (o3[a] < 0.f || o3[a] > h3[a]) { t1 = -1.f; }
      } else {
        float ta = (0.f - o3[a]) / d3[a], tb = (h3[a] - o3[a]) / d3[a];
        if (ta > tb) { float tmp = ta; ta = tb; tb = tmp; }
        if (ta > t0) t0 = ta;
        if (tb < t1) t1 = tb;
      }
    }
    float T = 1.f, W = 0.f, WT = 0.f;
    float t = t0, s = 0.f;
    int have_s = 0, have_terms = 0, steps = 0;
    float c0 = 0.f, g0 = 0.f;
    while (t < t1 && T > t_min) {
      ++steps;
      float x = (px + t * dx) * inv_vox, y = (py + t * dy) * inv_vox, z = (pz + t * dz) * inv_vox;
      int i = (int)x, j = (int)y, k = (int)z;
      if (i < 0) i = 0; if (i >= cx) i = cx - 1;
      if (j < 0) j = 0; if (j >= cy) j = cy - 1;
      if (k < 0) k = 0; if (k >= cz) k = cz - 1;
      int cells = skip[((size_t)k * cy + j) * cx + i];
      if (cells >= 2) {  /* No density within (cells - 1) voxels in any direction. */
        t += (cells - 1) * vox * inv_dn;
        have_s = 0;
        continue;
      }
      if (!have_s) {
        s = sdf_at(sdf, nx, ny, nz, x, y, z, trunc);
        have_terms = 0;
      }
      /* Far from the surface take sphere-tracing steps; in the band, fixed short steps. */
      float dl = gain * (s - margin);
      if (dl < band_step) dl = band_step;
      if (dl > max_step) dl = max_step;
      float tn = t + dl * inv_dn;
      if (tn > t1) { tn = t1; dl = (tn - t) * dn; }
      float s1 = sdf_at(sdf, nx, ny, nz, (px + tn * dx) * inv_vox, (py + tn * dy) * inv_vox,
                        (pz + tn * dz) * inv_vox, trunc);
      /* Both ends above the band: the segment's opacity is below exp(-band / beta). */
      if (s < band || s1 < band) {
        if (!have_terms) logistic_terms(s, beta, inv_beta, &c0, &g0);
        float c1, g1;
        logistic_terms(s1, beta, inv_beta, &c1, &g1);
        float alpha = (c0 - c1) / (c0 > 1e-10f ? c0 : 1e-10f);
        alpha = alpha < 0.f ? 0.f : (alpha > 1.f ? 1.f : alpha);
        float frac = 0.5f, ds = s - s1;
        if (ds > 1e-4f * beta) {
          float mass = c0 - c1 > 1e-12f ? c0 - c1 : 1e-12f;
          frac = (s - (g0 - g1) / mass) / ds;
          frac = frac < 0.f ? 0.f : (frac > 1.f ? 1.f : frac);
        }
        float w = T * alpha;
        W += w;
        WT += w * (t + frac * (tn - t));
        T *= 1.f - alpha;
        c0 = c1;
        g0 = g1;
        have_terms = 1;
      } else {
        have_terms = 0;
      }
      t = tn;
      s = s1;
      have_s = 1;
    }
    out_acc[r] = W;
    if (out_steps) out_steps[r] = steps;
    out_depth[r] = W > 0.f ? WT / W : INFINITY;
  }
}
"""

_lock = threading.Lock()
_library = None
_load_error = None
_pools = {}


def _pool(threads):
    """A persistent thread pool per size (threads block on futures, they do not spin)."""
    with _lock:
        if threads not in _pools:
            _pools[threads] = ThreadPoolExecutor(threads, thread_name_prefix="nerf_render")
        return _pools[threads]


def _cache_dir():
    root = os.environ.get("NERFCBF_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "nerfcbf_drake")
    return Path(root) / "kernels"


def _cpu_signature():
    try:
        with open("/proc/cpuinfo") as f:
            lines = [l for l in f if l.startswith(("model name", "flags"))][:2]
        return "".join(lines)
    except OSError:
        return platform.processor() + platform.machine()


def _compile(path):
    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC or install gcc)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        src = Path(tmp) / "kernel.c"
        src.write_text(_SOURCE)
        out = Path(tmp) / path.name
        # No -ffast-math: the kernel relies on IEEE inf for rays that hit nothing.
        # No OpenMP: a second OpenMP runtime next to torch's made both pools spin against
        # each other on 2 cores (small torch ops went from ~0.1 ms to ~9 ms). Python threads
        # split the rays instead (ctypes releases the GIL).
        cmd = [compiler, "-O3", "-march=native", "-fPIC", "-shared", "-fno-math-errno",
               str(src), "-o", str(out), "-lm"]
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"compiling the render kernel failed: {result.stderr[-2000:]}")
        os.replace(out, path)  # Atomic, so concurrent processes never load half a file.


def load_kernel():
    """Returns the compiled kernel library, or None when it cannot be built (reason logged)."""
    global _library, _load_error
    with _lock:
        if _library is not None or _load_error is not None:
            return _library
        if os.environ.get("NERFCBF_DISABLE_C_KERNEL"):
            _load_error = "disabled by NERFCBF_DISABLE_C_KERNEL"
            return None
        # -march=native code is only valid on this CPU model: key the cache by it too.
        digest = hashlib.sha256((_SOURCE + _cpu_signature()).encode()).hexdigest()[:16]
        path = _cache_dir() / f"render_{digest}.so"
        try:
            if not path.is_file():
                _compile(path)
            lib = ctypes.CDLL(str(path))
            lib.render_depth.restype = None
            lib.render_depth.argtypes = [
                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_int,
                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long,
                ctypes.c_long]
            lib.chessboard_distance.restype = None
            lib.chessboard_distance.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int,
                                                ctypes.c_int, ctypes.c_int, ctypes.c_void_p]
            lib.fuse_depth.restype = None
            lib.fuse_depth.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                                       ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_int,
                                       ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
            _library = lib
        except (OSError, RuntimeError) as e:
            _load_error = str(e)
        return _library


def kernel_error():
    """Why the kernel is unavailable (None when it loaded or was never tried)."""
    return _load_error


def render_depth_c(sdf, skip, params, poses, rays, num_threads, steps=None):
    """Runs the C kernel.

    Args:
        sdf: (nz, ny, nx) float32 C-contiguous numpy array.
        skip: (nz-1, ny-1, nx-1) uint8 numpy array, empty-space distance in cells.
        params: sequence of 14 floats (see the C source).
        poses: (N, 4, 4) float64 camera poses X_WC.
        rays: (P, 3) float32 camera-frame ray directions with z = 1.
        num_threads: OpenMP threads.
        steps: optional (N, P) int32 array that receives each ray's step count (profiling).

    Returns:
        depth (N, P) float32 (inf where nothing was hit), accumulated opacity (N, P) float32.
    """
    lib = load_kernel()
    if lib is None:
        raise RuntimeError(f"C render kernel unavailable: {_load_error}")
    sdf = np.ascontiguousarray(sdf, np.float32)
    skip = np.ascontiguousarray(skip, np.uint8)
    params = np.ascontiguousarray(params, np.float64)
    poses = np.ascontiguousarray(poses, np.float64)
    rays = np.ascontiguousarray(rays, np.float32)
    nz, ny, nx = sdf.shape
    assert skip.shape == (nz - 1, ny - 1, nx - 1) and params.shape == (14,)
    n, p = poses.shape[0], rays.shape[0]
    depth = np.empty((n, p), np.float32)
    acc = np.empty((n, p), np.float32)
    total = n * p

    def run(begin, end):
        lib.render_depth(sdf.ctypes.data, skip.ctypes.data, nx, ny, nz, params.ctypes.data,
                         poses.ctypes.data, n, rays.ctypes.data, p, depth.ctypes.data,
                         acc.ctypes.data, None if steps is None else steps.ctypes.data,
                         begin, end)

    threads = max(1, int(num_threads))
    if threads == 1 or total < 4096:
        run(0, total)
    else:
        # Several chunks per thread balance rays of unequal cost (near walls vs far).
        bounds = np.linspace(0, total, 4 * threads + 1).astype(np.int64)
        list(_pool(threads).map(run, bounds[:-1].tolist(), bounds[1:].tolist()))
    return depth, acc


def chessboard_distance_c(active, cap):
    """(nz, ny, nx) bool/uint8 array -> uint8 L-inf distance in cells to a nonzero cell."""
    lib = load_kernel()
    if lib is None:
        raise RuntimeError(f"C render kernel unavailable: {_load_error}")
    active = np.ascontiguousarray(active, np.uint8)
    out = np.empty_like(active)
    nz, ny, nx = active.shape
    lib.chessboard_distance(active.ctypes.data, nx, ny, nz, int(cap), out.ctypes.data)
    return out


def fuse_depth_c(sdf, weight, fuse_params, depth, X_WC, num_threads):
    """Fuses one depth frame into `sdf` and `weight` ((nz, ny, nx) float32, in place)."""
    lib = load_kernel()
    if lib is None:
        raise RuntimeError(f"C render kernel unavailable: {_load_error}")
    assert sdf.flags.c_contiguous and weight.flags.c_contiguous
    assert sdf.dtype == np.float32 and weight.dtype == np.float32
    depth = np.ascontiguousarray(depth, np.float32)
    X = np.ascontiguousarray(X_WC, np.float64)
    fp = np.ascontiguousarray(fuse_params, np.float64)
    nz, ny, nx = sdf.shape
    h, w = depth.shape
    del num_threads  # Serial: ~10 ms per frame; fusion is not on the control path.
    lib.fuse_depth(sdf.ctypes.data, weight.ctypes.data, nx, ny, nz, fp.ctypes.data, w, h,
                   depth.ctypes.data, X.ctypes.data)
