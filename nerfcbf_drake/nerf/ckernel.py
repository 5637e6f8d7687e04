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
   differences give the centroid of the logistic weight over a segment; one expf, one logf. */
static inline void logistic_terms(float s, float beta, float inv_beta, float *c, float *g) {
  float u = s * inv_beta;
  float e = expf(-fabsf(u));
  float inv = 1.f / (1.f + e);
  *c = u >= 0.f ? inv : e * inv;
  /* logf(1 + e) rather than log1pf(e): glibc's logf is several times faster, and the
     rounding of 1 + e (<= 6e-8) is the same as that of c itself. */
  *g = s * (*c) - beta * ((u > 0.f ? u : 0.f) + logf(1.f + e));
}

/* The two halves of logistic_terms: c (one expf) for the opacity, and g (one logf) for the
   centroid, which is only needed where a segment's weight matters. */
static inline float logistic_c(float s, float inv_beta, float *e_out) {
  float u = s * inv_beta;
  float e = expf(-fabsf(u));
  float inv = 1.f / (1.f + e);
  *e_out = e;
  return u >= 0.f ? inv : e * inv;
}

static inline float logistic_g(float s, float c, float e, float beta, float inv_beta) {
  float u = s * inv_beta;
  return s * c - beta * ((u > 0.f ? u : 0.f) + logf(1.f + e));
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
typedef struct {
  const float *sdf;
  const uint8_t *skip;
  int nx, ny, nz, cx, cy, cz;
  float vox, inv_vox, beta, inv_beta, trunc, t_near, t_far, band_step, gain, t_min, margin,
      max_step, band, hi_x, hi_y, hi_z, ox, oy, oz;
  int inactive_full_step;
} Ctx;

static void make_ctx(Ctx *c, const float *sdf, const uint8_t *skip, int nx, int ny, int nz,
                     const double *params) {
  c->ox = (float)params[0]; c->oy = (float)params[1]; c->oz = (float)params[2];
  c->sdf = sdf; c->skip = skip; c->nx = nx; c->ny = ny; c->nz = nz;
  c->cx = nx - 1; c->cy = ny - 1; c->cz = nz - 1;
  c->vox = (float)params[3]; c->inv_vox = 1.f / c->vox;
  c->beta = (float)params[4]; c->inv_beta = 1.f / c->beta;
  c->trunc = (float)params[5]; c->t_near = (float)params[6]; c->t_far = (float)params[7];
  c->band_step = (float)params[8]; c->gain = (float)params[9]; c->t_min = (float)params[10];
  c->margin = (float)params[11]; c->max_step = (float)params[12]; c->band = (float)params[13];
  c->inactive_full_step = c->gain * (c->band - c->margin) >= c->max_step;
  c->hi_x = (nx - 1) * c->vox; c->hi_y = (ny - 1) * c->vox; c->hi_z = (nz - 1) * c->vox;
}

/* Skip-grid value of the cell holding grid point (x, y, z) (voxel units), clamped into the
   grid. Clamping is conservative: a point inside the grid within L-inf distance r of (x, y, z)
   is also within r of the clamped point. */
static inline int skip_at(const Ctx *c, float x, float y, float z) {
  int i = (int)x, j = (int)y, k = (int)z;
  if (x < 0.f) i = 0; if (y < 0.f) j = 0; if (z < 0.f) k = 0;
  if (i >= c->cx) i = c->cx - 1;
  if (j >= c->cy) j = c->cy - 1;
  if (k >= c->cz) k = c->cz - 1;
  return c->skip[((size_t)k * c->cy + j) * c->cx + i];
}

/* One ray o + t d (grid-relative meters, t = z-depth) in flight. */
typedef struct {
  float px, py, pz, dx, dy, dz, dn, inv_dn, t, t1, T, W, WT, s, c0, e0, g0;
  int have_s, have_terms, have_g, have_g0, steps, extra_steps;
  long r;  /* output index */
} Ray;

static inline void ray_init(const Ctx *c, Ray *q, float px, float py, float pz, float dx,
                            float dy, float dz, float t_start) {
  q->px = px; q->py = py; q->pz = pz; q->dx = dx; q->dy = dy; q->dz = dz;
  q->dn = sqrtf(dx * dx + dy * dy + dz * dz);
  q->inv_dn = 1.f / q->dn;
  /* Clip to the grid box: outside it the map is empty. */
  float t0 = c->t_near, t1 = c->t_far;
  float o3[3] = {px, py, pz}, d3[3] = {dx, dy, dz}, h3[3] = {c->hi_x, c->hi_y, c->hi_z};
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
  if (t_start > t0) t0 = t_start;
  q->t = t0; q->t1 = t1;
  q->T = 1.f; q->W = 0.f; q->WT = 0.f; q->s = 0.f; q->c0 = 0.f; q->e0 = 0.f; q->g0 = 0.f;
  q->have_s = 0; q->have_terms = 0; q->have_g = 0; q->have_g0 = 0; q->steps = 0;
}

/* One step of a ray; returns 0 (and does nothing) once the ray is done. */
static inline int ray_step(const Ctx *c, Ray *q) {
  const float t = q->t;
  if (!(t < q->t1 && q->T > c->t_min)) return 0;
  const float inv_vox = c->inv_vox, beta = c->beta, inv_beta = c->inv_beta;
  const float trunc = c->trunc, band = c->band;
  const float px = q->px, py = q->py, pz = q->pz, dx = q->dx, dy = q->dy, dz = q->dz;
  ++q->steps;
  float x = (px + t * dx) * inv_vox, y = (py + t * dy) * inv_vox, z = (pz + t * dz) * inv_vox;
  int cells = skip_at(c, x, y, z);
  if (cells >= 2) {  /* No density within (cells - 1) voxels in any direction. */
    q->t = t + (cells - 1) * c->vox * q->inv_dn;
    q->have_s = 0;
    return 1;
  }
  float s = q->s, dl;
  /* In an inactive cell (cells == 1) every corner is above band, so s > band and, when
     gain * (band - margin) >= max_step, the step is max_step whatever s is: s is then only
     read (lazily) if the segment ends inside the band. */
  int lazy = 0;
  if (!q->have_s) {
    if (cells == 1 && c->inactive_full_step) lazy = 1;
    else s = sdf_at(c->sdf, c->nx, c->ny, c->nz, x, y, z, trunc);
    q->have_terms = 0;
  }
  if (lazy) {
    dl = c->max_step;
  } else {
    /* Far from the surface take sphere-tracing steps; in the band, fixed short steps. */
    dl = c->gain * (s - c->margin);
    if (dl < c->band_step) dl = c->band_step;
    if (dl > c->max_step) dl = c->max_step;
  }
  float tn = t + dl * q->inv_dn;
  if (tn > q->t1) { tn = q->t1; dl = (tn - t) * q->dn; }
  float s1 = sdf_at(c->sdf, c->nx, c->ny, c->nz, (px + tn * dx) * inv_vox,
                    (py + tn * dy) * inv_vox, (pz + tn * dz) * inv_vox, trunc);
  /* Both ends above the band: the segment's opacity is below exp(-band / beta). */
  if (s1 < band || (!lazy && s < band)) {
    if (lazy) s = sdf_at(c->sdf, c->nx, c->ny, c->nz, x, y, z, trunc);
    float c0 = q->c0, e0 = q->e0, e1;
    if (!q->have_terms) c0 = logistic_c(s, inv_beta, &e0);
    float c1 = logistic_c(s1, inv_beta, &e1);
    float alpha = (c0 - c1) / (c0 > 1e-10f ? c0 : 1e-10f);
    alpha = alpha < 0.f ? 0.f : (alpha > 1.f ? 1.f : alpha);
    float w = q->T * alpha;
    float frac = 0.5f, ds = s - s1;
    /* The centroid moves WT by at most w * (tn - t): skip its logs where that is < 1e-8 m. */
    q->have_g = 0;
    if (w > 1e-7f && ds > 1e-4f * beta) {
      float g0 = q->have_terms && q->have_g0 ? q->g0 : logistic_g(s, c0, e0, beta, inv_beta);
      float g1 = logistic_g(s1, c1, e1, beta, inv_beta);
      float mass = c0 - c1 > 1e-12f ? c0 - c1 : 1e-12f;
      frac = (s - (g0 - g1) / mass) / ds;
      frac = frac < 0.f ? 0.f : (frac > 1.f ? 1.f : frac);
      q->g0 = g1;
      q->have_g = 1;
    }
    q->have_g0 = q->have_g;
    q->W += w;
    q->WT += w * (t + frac * (tn - t));
    q->T *= 1.f - alpha;
    q->c0 = c1;
    q->e0 = e1;
    q->have_terms = 1;
  } else {
    q->have_terms = 0;
    q->have_g0 = 0;
  }
  q->t = tn;
  q->s = s1;
  q->have_s = 1;
  return 1;
}

/* Conservative common start depth of a bundle of rays o + t (dc + e), |e| <= rho, t = z-depth:
   march the bundle's cone through the skip grid. At depth t the bundle lies within rho * t of
   the axis point q(t) = o + t dc; a skip value k at q guarantees no active cell within L-inf
   (k - 1) voxels of q, so every ray of the bundle may advance by
   dt = ((k - 1) vox - rho (t + dt)) / |dc|, i.e. dt = ((k - 1) vox - rho t) / (|dc| + rho).
   The march stops where that falls below a quarter voxel (or the bundle reaches t_far). */
static inline float cone_start(const Ctx *c, float px, float py, float pz, float dx, float dy,
                               float dz, float rho, float t, int *out_steps) {
  const float vox = c->vox, inv_vox = c->inv_vox;
  const float dn = sqrtf(dx * dx + dy * dy + dz * dz), inv_den = 1.f / (dn + rho);
  const float min_dt = 0.25f * vox / dn;
  int steps = 0;
  while (t < c->t_far) {
    ++steps;
    int k = skip_at(c, (px + t * dx) * inv_vox, (py + t * dy) * inv_vox,
                    (pz + t * dz) * inv_vox);
    float dt = ((k - 1) * vox - rho * t) * inv_den;
    if (dt < min_dt) break;
    t += dt;
  }
  *out_steps += steps;
  return t;
}

/* Renders n_poses x (height x width) rays; `rays` holds the camera-frame directions of the
   pixels in row-major order (z = 1). Pixels are processed in tiles of tile x tile pixels
   (tile <= 1: each ray on its own) whose bundle is first marched by cone_start; each
   pixel's ray then starts at the tile's depth. Work units [u_begin, u_end) index
   tile * n_poses + pose. out_steps (optional) receives the per-ray step count, the tile's
   cone steps spread over its pixels. */
/* Walks the rays of work units [u, u_end) in order; computes each tile's cone start. */
typedef struct {
  const Ctx *c;
  const double *poses;
  const float *rays, *tiles;
  long u, u_end, n_poses, n_rays;
  int width, tile, tw, idx, n_px, u0, v0, cols, cone_steps;
  float px, py, pz, t_start;
  const double *X;
  long pose;
} Cursor;

static int next_ray(Cursor *k, Ray *q) {
  while (k->idx >= k->n_px) {
    if (k->u >= k->u_end) return 0;
    /* Tile-major: consecutive units render one tile at every pose, and nearby candidate
       poses read nearly the same grid cells, so they stay in cache. */
    const long u = k->u++, tl = u / k->n_poses;
    k->pose = u % k->n_poses;
    k->X = k->poses + 16 * k->pose;
    const int height = (int)(k->n_rays / k->width);
    k->u0 = (int)(tl % k->tw) * k->tile;
    k->v0 = (int)(tl / k->tw) * k->tile;
    const int u1 = k->u0 + k->tile < k->width ? k->u0 + k->tile : k->width;
    const int v1 = k->v0 + k->tile < height ? k->v0 + k->tile : height;
    k->cols = u1 - k->u0;
    k->n_px = (v1 - k->v0) * k->cols;
    k->idx = 0;
    const double *X = k->X;
    k->px = (float)X[3] - k->c->ox; k->py = (float)X[7] - k->c->oy;
    k->pz = (float)X[11] - k->c->oz;
    k->t_start = k->c->t_near;
    k->cone_steps = 0;
    if (k->tiles) {
      const float *b = k->tiles + 3 * tl;  /* axis (b0, b1, 1) and radius b2 */
      float dx = (float)(X[0] * b[0] + X[1] * b[1] + X[2]);
      float dy = (float)(X[4] * b[0] + X[5] * b[1] + X[6]);
      float dz = (float)(X[8] * b[0] + X[9] * b[1] + X[10]);
      k->t_start = cone_start(k->c, k->px, k->py, k->pz, dx, dy, dz, b[2], k->c->t_near,
                              &k->cone_steps);
    }
  }
  const int i = k->idx++;
  const long ray = (long)(k->v0 + i / k->cols) * k->width + k->u0 + i % k->cols;
  const float *rc = k->rays + 3 * ray;
  const double *X = k->X;
  float dx = (float)(X[0] * rc[0] + X[1] * rc[1] + X[2] * rc[2]);
  float dy = (float)(X[4] * rc[0] + X[5] * rc[1] + X[6] * rc[2]);
  float dz = (float)(X[8] * rc[0] + X[9] * rc[1] + X[10] * rc[2]);
  ray_init(k->c, q, k->px, k->py, k->pz, dx, dy, dz, k->t_start);
  q->r = k->pose * k->n_rays + ray;
  q->extra_steps = (k->cone_steps + k->n_px - 1) / k->n_px;
  return 1;
}

#define PACKET 8

/* Renders n_poses x (height x width) rays; `rays` holds the camera-frame directions of the
   pixels in row-major order (z = 1). Pixels are processed in tiles of tile x tile pixels.
   With `tiles` (per tile: the mean camera ray's x, y and the largest distance of a pixel ray
   from it), each tile's ray bundle is first marched by cone_start, and each pixel's ray
   starts at that depth; with tiles == NULL every ray starts at t_near. Work units
   [u_begin, u_end) index tile * n_poses + pose. out_steps (optional) receives the per-ray
   step count, the tile's cone steps spread over its pixels.
   PACKET rays are marched in round-robin: each step is a chain of dependent loads, and
   interleaving independent rays lets the CPU overlap them. */
void render_depth(const float *sdf, const uint8_t *skip, int nx, int ny, int nz,
                  const double *params, const double *poses, int n_poses,
                  const float *rays, int width, int height, int tile, const float *tiles,
                  float *out_depth, float *out_acc, int *out_steps, long u_begin,
                  long u_end) {
  Ctx ctx;
  make_ctx(&ctx, sdf, skip, nx, ny, nz, params);
  if (tile < 1) tile = 1;
  const int tw = (width + tile - 1) / tile, th = (height + tile - 1) / tile;
  const long total = (long)n_poses * tw * th;
  if (u_end > total) u_end = total;
  Cursor cur = {&ctx, poses, rays, tiles, u_begin, u_end, n_poses, (long)width * height,
                width, tile, tw, 0, 0, 0, 0, 1, 0, 0.f, 0.f, 0.f, 0.f, poses, 0};
  Ray pk[PACKET];
  int live[PACKET], n_live = 0;
  for (int a = 0; a < PACKET; ++a) n_live += live[a] = next_ray(&cur, &pk[a]);
  while (n_live > 0) {
    for (int a = 0; a < PACKET; ++a) {
      if (!live[a]) continue;
      Ray *q = &pk[a];
      if (ray_step(&ctx, q)) continue;
      out_acc[q->r] = q->W;
      if (out_steps) out_steps[q->r] = q->steps + q->extra_steps;
      out_depth[q->r] = q->W > 0.f ? q->WT / q->W : INFINITY;
      if (!(live[a] = next_ray(&cur, q))) --n_live;
    }
  }
}
"""

_lock = threading.Lock()
_library = None
_load_error = None
_pools = {}
_bundle_cache = {}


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
                ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                ctypes.c_void_p, ctypes.c_long, ctypes.c_long]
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


def tile_bundles(rays, image_shape, tile):
    """Per pixel tile, the ray bundle the C kernel cone-marches: (n_tiles, 3) float32 rows
    (x, y of the tiles's mean camera ray (z = 1), the largest distance of one of its pixel
    rays from that mean), tiles in row-major order.

    Args:
        rays: (h * w, 3) camera-frame ray directions with z = 1, row-major pixels.
        image_shape: (h, w).
        tile: tile side in pixels (edge tiles may be smaller).
    """
    h, w = image_shape
    rc = np.asarray(rays, np.float64).reshape(h, w, 3)
    # Cached per camera: renderers are rebuilt at every map commit, and the loop below takes
    # ~15 ms, which the first prediction after a commit would otherwise pay.
    key = (h, w, int(tile), rc.tobytes())
    with _lock:
        if key in _bundle_cache:
            return _bundle_cache[key]
    out = []
    for v0 in range(0, h, tile):
        for u0 in range(0, w, tile):
            block = rc[v0:v0 + tile, u0:u0 + tile].reshape(-1, 3)
            mean = block.mean(axis=0)
            mean[2] = 1.0
            rho = np.sqrt(((block - mean) ** 2).sum(axis=1)).max()
            # Rounded up: the bundle radius must not be underestimated.
            out.append((mean[0], mean[1], rho * 1.0001 + 1e-6))
    out = np.asarray(out, np.float32)
    out.flags.writeable = False
    with _lock:
        if len(_bundle_cache) >= 8:
            _bundle_cache.clear()
        _bundle_cache[key] = out
    return out


def render_depth_c(sdf, skip, params, poses, rays, num_threads, steps=None, image_shape=None,
                   tile=1, bundles=None):
    """Runs the C kernel.

    Args:
        sdf: (nz, ny, nx) float32 C-contiguous numpy array.
        skip: (nz-1, ny-1, nx-1) uint8 numpy array, empty-space distance in cells.
        params: sequence of 14 floats (see the C source).
        poses: (N, 4, 4) float64 camera poses X_WC.
        rays: (P, 3) float32 camera-frame ray directions with z = 1, row-major pixels.
        num_threads: Python threads to split the work over (1: the calling thread only).
        steps: optional (N, P) int32 array that receives each ray's step count (profiling).
        image_shape: (h, w) with h * w = P; needed for tile > 1 (default: one row).
        tile: pixel tile size; each tile's ray bundle is cone-marched through the skip grid
            once and its pixels start from that conservative depth (1: no tiles).
        bundles: tile_bundles(rays, image_shape, tile), if already computed.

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
    h, w = image_shape if image_shape is not None else (1, p)
    assert h * w == p
    tile = max(1, int(tile))
    if tile > 1 and bundles is None:
        bundles = tile_bundles(rays, (h, w), tile)
    bundles = None if tile == 1 else np.ascontiguousarray(bundles, np.float32)
    n_tiles = (-(-w // tile)) * (-(-h // tile))
    if bundles is not None and bundles.shape != (n_tiles, 3):
        raise ValueError(f"bundles {bundles.shape} do not match {n_tiles} tiles of {tile} px")
    depth = np.empty((n, p), np.float32)
    acc = np.empty((n, p), np.float32)
    units = n * n_tiles

    def run(begin, end):
        lib.render_depth(sdf.ctypes.data, skip.ctypes.data, nx, ny, nz, params.ctypes.data,
                         poses.ctypes.data, n, rays.ctypes.data, w, h, tile,
                         None if bundles is None else bundles.ctypes.data, depth.ctypes.data,
                         acc.ctypes.data, None if steps is None else steps.ctypes.data,
                         begin, end)

    threads = max(1, int(num_threads))
    if threads == 1 or n * p < 4096:
        run(0, units)
    else:
        # Several chunks per thread balance rays of unequal cost (near walls vs far).
        bounds = np.linspace(0, units, 4 * threads + 1).astype(np.int64)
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
