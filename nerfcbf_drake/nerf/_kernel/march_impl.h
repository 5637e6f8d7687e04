/* The render kernel: the same algorithm as fast_render.FastDepthRenderer._render_torch,
   written per ray. Included by march_scalar.c (NSK_ISA scalar) and march_avx2.c (NSK_ISA
   avx2, NSK_AVX2 1, every function compiled for AVX2 + FMA), which gives each entry point an
   ISA suffix: render_depth_scalar, render_depth_avx2, ... (declared in march.h). */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

#include "march.h"

#ifndef NSK_AVX2
#define NSK_AVX2 0
#endif
#define NSK_CAT2(a, b) a##_##b
#define NSK_CAT(a, b) NSK_CAT2(a, b)
#define NSK_FN(name) NSK_CAT(name, NSK_ISA)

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

/* The first / last vertex index of the frustum box along an axis at grid coordinate x,
   clamped in double precision (a float-to-int cast out of int's range is undefined); a NaN
   gives an empty range. */
static inline int index_lo(double x) {
  x = floor(x);
  return !(x >= 0.0) ? 0 : x > 1e9 ? 1000000000 : (int)x;
}

static inline int index_hi(double x, int n) {
  x = ceil(x);
  return !(x >= -1.0) ? -1 : x > n - 1 ? n - 1 : (int)x;
}

/* Projective truncated-SDF fusion of one depth frame into the vertex grid (running mean).
   X: camera pose X_WC, row-major 4x4. Only the vertices inside the axis-aligned box of the
   camera frustum (to the farthest valid depth) are visited. With free_depth > 0, a pixel with
   no return (+inf: nothing within the sensor's range) is evidence of free space up to
   free_depth, which the frustum box then reaches too; with free_unseen_only, only for the
   vertices nothing has observed yet (weight 0): a no-return ray passes beside thin things
   whose vertices project into its pixel. */
void NSK_FN(fuse_depth)(float *sdf, float *weight, int nx, int ny, int nz,
                        const FuseParams *fp, int width, int height, const float *depth,
                        const double *X) {
  const double vox = fp->voxel_size, trunc = fp->truncation, max_w = fp->max_weight;
  const double fx = fp->fx, fy = fp->fy, cx = fp->cx, cy = fp->cy, dmin = fp->depth_min;
  const double *o = fp->origin, free_depth = fp->free_depth;
  double far = fp->far;
  if (!(far > 0.0)) {
    far = 0.0;
    for (int a = 0; a < width * height; ++a) {
      if (isfinite(depth[a]) && depth[a] > far) far = depth[a];
      if (free_depth > 0.0 && depth[a] == INFINITY && free_depth > far) far = free_depth;
    }
    if (far <= 0.0) return;
    far += trunc;
  }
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
  /* The box in the full grid's indices, then in the arrays' (a tile of it). */
  const int *off = fp->offset, *full = fp->full;
  int i0 = index_lo((lo[0] - o[0]) / vox), i1 = index_hi((hi[0] - o[0]) / vox, full[0]);
  int j0 = index_lo((lo[1] - o[1]) / vox), j1 = index_hi((hi[1] - o[1]) / vox, full[1]);
  int k0 = index_lo((lo[2] - o[2]) / vox), k1 = index_hi((hi[2] - o[2]) / vox, full[2]);
  i0 = i0 - off[0] > 0 ? i0 - off[0] : 0; i1 = i1 - off[0] < nx - 1 ? i1 - off[0] : nx - 1;
  j0 = j0 - off[1] > 0 ? j0 - off[1] : 0; j1 = j1 - off[1] < ny - 1 ? j1 - off[1] : ny - 1;
  k0 = k0 - off[2] > 0 ? k0 - off[2] : 0; k1 = k1 - off[2] < nz - 1 ? k1 - off[2] : nz - 1;
  for (int k = k0; k <= k1; ++k)
    for (int j = j0; j <= j1; ++j)
      for (int i = i0; i <= i1; ++i) {
        double wx = o[0] + (i + off[0]) * vox - X[3], wy = o[1] + (j + off[1]) * vox - X[7];
        double wz = o[2] + (k + off[2]) * vox - X[11];
        /* World -> camera: R^T (p - t). */
        double z = X[2] * wx + X[6] * wy + X[10] * wz;
        if (z <= dmin) continue;
        double x = X[0] * wx + X[4] * wy + X[8] * wz;
        double y = X[1] * wx + X[5] * wy + X[9] * wz;
        int u = (int)floor(fx * x / z + cx), v = (int)floor(fy * y / z + cy);
        if (u < 0 || u >= width || v < 0 || v >= height) continue;
        float d = depth[v * width + u];
        size_t a = ((size_t)k * ny + j) * nx + i;
        double phi;
        if (isfinite(d) && d > 0.f) phi = d - z;
        else if (d == INFINITY && z <= free_depth &&
                 !(fp->free_unseen_only && weight[a] > 0.f)) phi = trunc;
        else continue;
        if (phi <= -trunc) continue;
        if (phi > trunc) phi = trunc;
        /* Behind the surface the evidence fades out linearly: occluded vertices near
           silhouettes would otherwise fatten objects. */
        double wn = phi >= 0.0 ? 1.0 : 1.0 + phi / trunc;
        float w = weight[a];
        sdf[a] = (float)((sdf[a] * w + phi * wn) / (w + wn));
        weight[a] = (float)(w + wn < max_w ? w + wn : max_w);
      }
}

typedef struct {
  const float *sdf;
  const uint8_t *skip;
  const int32_t *sdf_table, *skip_table;  /* block storage where sdf is NULL (march.h) */
  const float *sdf_pool;
  const uint8_t *skip_pool;
  int bx, by, kx, ky;  /* blocks per row / column of the vertex and the cell tables */
  int nx, ny, nz, cx, cy, cz;
  float vox, inv_vox, beta, inv_beta, trunc, t_near, t_far, band_step, gain, t_min, margin,
      max_step, band, hi_x, hi_y, hi_z, ox, oy, oz;
  int inactive_full_step;
} Ctx;

static void make_ctx(Ctx *c, const MarchParams *p, const RenderJob *job) {
  const int nx = job->nx, ny = job->ny, nz = job->nz;
  c->ox = (float)p->origin[0]; c->oy = (float)p->origin[1]; c->oz = (float)p->origin[2];
  c->sdf = job->sdf; c->skip = job->skip; c->nx = nx; c->ny = ny; c->nz = nz;
  c->sdf_table = job->sdf_table; c->skip_table = job->skip_table;
  c->sdf_pool = job->sdf_pool; c->skip_pool = job->skip_pool;
  c->bx = (nx + 7) >> 3; c->by = (ny + 7) >> 3;
  c->kx = (nx + 6) >> 3; c->ky = (ny + 6) >> 3;  /* nx - 1 cells */
  c->cx = nx - 1; c->cy = ny - 1; c->cz = nz - 1;
  c->vox = (float)p->voxel_size; c->inv_vox = 1.f / c->vox;
  c->beta = (float)p->beta; c->inv_beta = 1.f / c->beta;
  c->trunc = (float)p->truncation; c->t_near = (float)p->t_near; c->t_far = (float)p->t_far;
  c->band_step = (float)p->band_step; c->gain = (float)p->gain;
  c->t_min = (float)p->min_transmittance; c->margin = (float)p->margin;
  c->max_step = (float)p->max_step; c->band = (float)p->band;
  c->inactive_full_step = c->gain * (c->band - c->margin) >= c->max_step;
  c->hi_x = (nx - 1) * c->vox; c->hi_y = (ny - 1) * c->vox; c->hi_z = (nz - 1) * c->vox;
}

/* Block storage: the skip value of cell (i, j, k) and the SDF of vertex (i, j, k). */
static inline int skip_block(const Ctx *c, int i, int j, int k) {
  const int32_t s = c->skip_table[((size_t)(k >> 3) * c->ky + (j >> 3)) * c->kx + (i >> 3)];
  return c->skip_pool[((size_t)s << 9) | (size_t)(((k & 7) << 6) | ((j & 7) << 3) | (i & 7))];
}

/* Vertex (i, j, k)'s cell corner in its block: a block of the SDF pool holds its 8^3
   vertices and the first layer of its +x, +y and +z neighbours (9^3 values), so the 8 corners
   of any cell lie in the block of its lowest corner. */
static inline const float *vertex_block(const Ctx *c, int i, int j, int k) {
  const int32_t s = c->sdf_table[((size_t)(k >> 3) * c->by + (j >> 3)) * c->bx + (i >> 3)];
  return c->sdf_pool + (size_t)s * 729 + (size_t)((k & 7) * 81 + (j & 7) * 9 + (i & 7));
}

static inline void block_corners(const Ctx *c, int i, int j, int k, float v[8]) {
  const float *p = vertex_block(c, i, j, k);
  v[0] = p[0]; v[1] = p[1]; v[2] = p[9]; v[3] = p[10];
  v[4] = p[81]; v[5] = p[82]; v[6] = p[90]; v[7] = p[91];
}

/* Trilinear SDF at voxel coordinates (x, y, z) from the context's storage (dense or
   blocks); outside the grid reads `outside`. */
static inline float ctx_sdf(const Ctx *c, float x, float y, float z, float outside) {
  const int nx = c->nx, ny = c->ny, nz = c->nz;
  if (!(x >= 0.f && y >= 0.f && z >= 0.f && x <= nx - 1 && y <= ny - 1 && z <= nz - 1))
    return outside;
  int i = (int)x, j = (int)y, k = (int)z;
  if (i > nx - 2) i = nx - 2;
  if (j > ny - 2) j = ny - 2;
  if (k > nz - 2) k = nz - 2;
  float fx = x - i, fy = y - j, fz = z - k, v[8];
  if (c->sdf) {
    const size_t sy = (size_t)nx, sz = (size_t)nx * ny;
    const float *p = c->sdf + k * sz + j * sy + i;
    v[0] = p[0]; v[1] = p[1]; v[2] = p[sy]; v[3] = p[sy + 1];
    v[4] = p[sz]; v[5] = p[sz + 1]; v[6] = p[sz + sy]; v[7] = p[sz + sy + 1];
  } else {
    block_corners(c, i, j, k, v);
  }
  float c00 = v[0] + fx * (v[1] - v[0]);
  float c10 = v[2] + fx * (v[3] - v[2]);
  float c01 = v[4] + fx * (v[5] - v[4]);
  float c11 = v[6] + fx * (v[7] - v[6]);
  float c0 = c00 + fy * (c10 - c00);
  float c1 = c01 + fy * (c11 - c01);
  return c0 + fz * (c1 - c0);
}

/* Skip-grid value of the cell holding grid point (x, y, z) (voxel units), clamped into the
   grid. Clamping is conservative: a point inside the grid within L-inf distance r of (x, y, z)
   is also within r of the clamped point. */
static inline int skip_at(const Ctx *c, float x, float y, float z) {
  int i = (int)x, j = (int)y, k = (int)z;
  if (x < 0.f) i = 0;
  if (y < 0.f) j = 0;
  if (z < 0.f) k = 0;
  if (i >= c->cx) i = c->cx - 1;
  if (j >= c->cy) j = c->cy - 1;
  if (k >= c->cz) k = c->cz - 1;
  if (c->skip_table) return skip_block(c, i, j, k);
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
    else s = ctx_sdf(c, x, y, z, trunc);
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
  float s1 = ctx_sdf(c, (px + tn * dx) * inv_vox, (py + tn * dy) * inv_vox,
                     (pz + tn * dz) * inv_vox, trunc);
  /* Both ends above the band: the segment's opacity is below exp(-band / beta). */
  if (s1 < band || (!lazy && s < band)) {
    if (lazy) s = ctx_sdf(c, x, y, z, trunc);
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
   The march stops where that falls below a quarter voxel (or the bundle reaches t_far, or
   t_stop: a caller that needs no start beyond t_stop gets some depth >= t_stop there). */
static inline float cone_start(const Ctx *c, float px, float py, float pz, float dx, float dy,
                               float dz, float rho, float t, float t_stop, int *out_steps) {
  const float vox = c->vox, inv_vox = c->inv_vox;
  const float dn = sqrtf(dx * dx + dy * dy + dz * dz), inv_den = 1.f / (dn + rho);
  const float min_dt = 0.25f * vox / dn;
  int steps = 0;
  while (t < c->t_far && t < t_stop) {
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

/* Where the marchers get rays from and where finished rays go: full images (Cursor) or the
   per-pose minimum depth (MinCursor). */
typedef struct Source {
  int (*next)(struct Source *, Ray *);
  /* cut != 0: the ray was abandoned (see `cut`), W and WT are partial. */
  void (*finish)(struct Source *, long r, float W, float WT, int steps, int cut);
  /* A ray whose depth can no longer fall below *cut may be abandoned: once it is at t and
     its weights so far average WT / W, its depth is a mean of those and of points beyond t.
     +inf for full images. */
  const float *cut;
} Source;

static const float NO_CUT = INFINITY;

/* Whether a ray at t with weights W, WT so far ends beyond `cut` whatever lies ahead. */
static inline int beyond_cut(float t, float W, float WT, float cut) {
  return t >= cut && WT >= cut * W;
}

/* Walks the rays of work units [u, u_end) in order (unit = tile * n_poses + pose); computes
   each tile's cone start; writes each finished ray into the output images. */
typedef struct {
  Source src;
  const Ctx *c;
  const double *poses;
  const float *rays, *tiles;
  long u, u_end, n_poses, n_rays;
  int width, tile, tw, idx, n_px, u0, v0, cols, cone_steps;
  float px, py, pz, t_start;
  const double *X;
  long pose;
  float *out_depth, *out_acc;
  int32_t *out_steps;
} Cursor;

/* The world-frame direction of camera ray rc at pose X (row-major 4x4). */
static inline void rotate(const double *X, const float *rc, float *dx, float *dy, float *dz) {
  *dx = (float)(X[0] * rc[0] + X[1] * rc[1] + X[2] * rc[2]);
  *dy = (float)(X[4] * rc[0] + X[5] * rc[1] + X[6] * rc[2]);
  *dz = (float)(X[8] * rc[0] + X[9] * rc[1] + X[10] * rc[2]);
}

/* The conservative start depth of tile `tl` at pose X (t_near without tile bundles); where
   it is at least t_stop, some depth >= t_stop (cone_start). */
static inline float tile_start(const Ctx *c, const double *X, const float *tiles, long tl,
                               float px, float py, float pz, float t_stop, int *cone_steps) {
  if (!tiles) return c->t_near;
  const float *b = tiles + 3 * tl;  /* axis (b0, b1, 1) and radius b2 */
  const float axis[3] = {b[0], b[1], 1.f};
  float dx, dy, dz;
  rotate(X, axis, &dx, &dy, &dz);
  return cone_start(c, px, py, pz, dx, dy, dz, b[2], c->t_near, t_stop, cone_steps);
}

static int next_ray(Source *src, Ray *q) {
  Cursor *k = (Cursor *)src;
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
    k->cone_steps = 0;
    k->t_start = tile_start(k->c, X, k->tiles, tl, k->px, k->py, k->pz, INFINITY,
                            &k->cone_steps);
  }
  const int i = k->idx++;
  const long ray = (long)(k->v0 + i / k->cols) * k->width + k->u0 + i % k->cols;
  float dx, dy, dz;
  rotate(k->X, k->rays + 3 * ray, &dx, &dy, &dz);
  ray_init(k->c, q, k->px, k->py, k->pz, dx, dy, dz, k->t_start);
  q->r = k->pose * k->n_rays + ray;
  q->extra_steps = (k->cone_steps + k->n_px - 1) / k->n_px;
  return 1;
}

static void image_finish(Source *src, long r, float W, float WT, int steps, int cut) {
  Cursor *k = (Cursor *)src;
  (void)cut;  /* Never set: full images have no cut. */
  k->out_acc[r] = W;
  if (k->out_steps) k->out_steps[r] = steps;
  k->out_depth[r] = W > 0.f ? WT / W : INFINITY;
}

/* The minimum depth of one pose's image, by branch and bound over its tiles. Every pixel of a
   tile starts at the tile's cone start t0, and its expected depth is a weighted mean of
   points beyond t0, so t0 bounds the tile's depths from below. Tiles are visited in order of
   t0, and the first whose bound reaches the best depth found so far ends the search: the
   result equals the minimum of the full image, with only the tiles that could hold it
   rendered. */
typedef struct {
  float t0;
  int tile;
  int pose;  /* within the pose group */
} TileBound;

typedef struct {
  Source src;
  const Ctx *c;
  const double *X, *group_poses;
  const float *rays;
  TileBound *order;
  int n_tiles, next_tile, width, height, tile, tw, idx, n_px, u0, v0, cols;
  float px, py, pz, t_start, best, cut, depth_min, depth_max, hit_opacity;
  long rays_rendered;
} MinCursor;

static int min_next(Source *src, Ray *q) {
  MinCursor *m = (MinCursor *)src;
  while (m->idx >= m->n_px) {
    if (m->next_tile >= m->n_tiles) return 0;
    const TileBound tb = m->order[m->next_tile];
    /* A depth below depth_min reads 0: such a tile bounds nothing. The margin covers the
       rounding of WT / W (a mean of points >= t0 may round a few ulps below t0). */
    const float bound = tb.t0 >= m->depth_min ? tb.t0 * (1.f - 1e-5f) : 0.f;
    if (bound >= m->best) { m->next_tile = m->n_tiles; return 0; }
    ++m->next_tile;
    m->X = m->group_poses + 16 * tb.pose;
    m->px = (float)m->X[3] - m->c->ox; m->py = (float)m->X[7] - m->c->oy;
    m->pz = (float)m->X[11] - m->c->oz;
    m->u0 = (tb.tile % m->tw) * m->tile;
    m->v0 = (tb.tile / m->tw) * m->tile;
    const int u1 = m->u0 + m->tile < m->width ? m->u0 + m->tile : m->width;
    const int v1 = m->v0 + m->tile < m->height ? m->v0 + m->tile : m->height;
    m->cols = u1 - m->u0;
    m->n_px = (v1 - m->v0) * m->cols;
    m->idx = 0;
    m->t_start = tb.t0;
  }
  const int i = m->idx++;
  const long ray = (long)(m->v0 + i / m->cols) * m->width + m->u0 + i % m->cols;
  float dx, dy, dz;
  rotate(m->X, m->rays + 3 * ray, &dx, &dy, &dz);
  ray_init(m->c, q, m->px, m->py, m->pz, dx, dy, dz, m->t_start);
  q->r = ray;
  q->extra_steps = 0;
  return 1;
}

/* The value the CBF takes from a pixel (cbf.min_depth of render.finalize_depth's image). */
static void min_finish(Source *src, long r, float W, float WT, int steps, int cut) {
  MinCursor *m = (MinCursor *)src;
  (void)r; (void)steps;
  ++m->rays_rendered;
  if (cut) return;  /* Its depth is beyond the best one: it cannot be the minimum. */
  float v = m->depth_max;
  if (W >= m->hit_opacity && W > 0.f) {
    const float d = WT / W;
    if (d <= m->depth_max) v = d < m->depth_min ? 0.f : d;
  }
  if (v < m->best) {
    m->best = v;
    /* Slightly beyond the best depth, so that a mean rounded a few ulps low cannot hide a
       ray that would tie it. */
    m->cut = v * (1.f + 1e-5f);
  }
}

static int cmp_bound(const void *a, const void *b) {
  const float x = ((const TileBound *)a)->t0, y = ((const TileBound *)b)->t0;
  return (x > y) - (x < y);
}

#if !NSK_AVX2
#define PACKET 8

/* PACKET rays are marched in round-robin: each step is a chain of dependent loads, and
   interleaving independent rays lets the CPU overlap them. */
static void march_scalar(const Ctx *ctx, Source *src) {
  Ray pk[PACKET];
  int live[PACKET], n_live = 0;
  for (int a = 0; a < PACKET; ++a) n_live += live[a] = src->next(src, &pk[a]);
  while (n_live > 0) {
    for (int a = 0; a < PACKET; ++a) {
      if (!live[a]) continue;
      Ray *q = &pk[a];
      int cut = 0;
      if (ray_step(ctx, q) && !(cut = beyond_cut(q->t, q->W, q->WT, *src->cut))) continue;
      src->finish(src, q->r, q->W, q->WT, q->steps + q->extra_steps, cut);
      if (!(live[a] = src->next(src, q))) --n_live;
    }
  }
}
#endif

#if NSK_AVX2

/* ---- 8-lane AVX2 ray marcher: the same algorithm as ray_step, 8 rays per instruction. ----
   Each lane holds one ray; a finished lane is refilled with the next ray at once, so the
   lanes stay busy. Grid values are fetched with scalar loads (gathers are slower than that
   on the Zen cores this was tuned on) and everything else runs in vector registers:
   trilinear weights, the logistic terms (a Cephes-style exp and an atanh series for
   log(1 + e), both within ~2 float ulps of libm over the range used) and the segment
   quadrature. Results match the scalar kernel to float rounding. */

static inline __m256 v8_exp_neg(__m256 x) {  /* exp(x) for x <= 0 (clamped at -87) */
  x = _mm256_max_ps(x, _mm256_set1_ps(-87.f));
  __m256 fx = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                              _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(y, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.f)));
  __m256i n = _mm256_cvtps_epi32(fx);
  __m256i p2 = _mm256_slli_epi32(_mm256_add_epi32(n, _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(p2));
}

static inline __m256 v8_log1p_unit(__m256 e) {  /* log(1 + e) for e in [0, 1] */
  /* log(1 + e) = 2 atanh(z), z = e / (2 + e) <= 1/3: the series to z^15 is good to 1e-9. */
  __m256 z = _mm256_div_ps(e, _mm256_add_ps(e, _mm256_set1_ps(2.f)));
  __m256 z2 = _mm256_mul_ps(z, z);
  __m256 p = _mm256_set1_ps(1.f / 15.f);
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f / 13.f));
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f / 11.f));
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f / 9.f));
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f / 7.f));
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f / 5.f));
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f / 3.f));
  p = _mm256_fmadd_ps(p, z2, _mm256_set1_ps(1.f));
  return _mm256_mul_ps(_mm256_add_ps(z, z), p);
}

static inline __m256 v8_lerp(__m256 a, __m256 b, __m256 f) {
  return _mm256_fmadd_ps(f, _mm256_sub_ps(b, a), a);
}

/* Trilinear SDF at voxel coordinates for the lanes in `need` (others read `outside`). */
static inline __m256 v8_sdf(const Ctx *c, __m256 x, __m256 y, __m256 z, int need) {
  const __m256 zero = _mm256_setzero_ps();
  const __m256 hx = _mm256_set1_ps((float)(c->nx - 1)), hy = _mm256_set1_ps((float)(c->ny - 1));
  const __m256 hz = _mm256_set1_ps((float)(c->nz - 1));
  __m256 in = _mm256_and_ps(
      _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(x, zero, _CMP_GE_OQ),
                                  _mm256_cmp_ps(y, zero, _CMP_GE_OQ)),
                    _mm256_and_ps(_mm256_cmp_ps(z, zero, _CMP_GE_OQ),
                                  _mm256_cmp_ps(x, hx, _CMP_LE_OQ))),
      _mm256_and_ps(_mm256_cmp_ps(y, hy, _CMP_LE_OQ), _mm256_cmp_ps(z, hz, _CMP_LE_OQ)));
  x = _mm256_min_ps(_mm256_max_ps(x, zero), hx);
  y = _mm256_min_ps(_mm256_max_ps(y, zero), hy);
  z = _mm256_min_ps(_mm256_max_ps(z, zero), hz);
  __m256i i = _mm256_min_epi32(_mm256_cvttps_epi32(x), _mm256_set1_epi32(c->nx - 2));
  __m256i j = _mm256_min_epi32(_mm256_cvttps_epi32(y), _mm256_set1_epi32(c->ny - 2));
  __m256i k = _mm256_min_epi32(_mm256_cvttps_epi32(z), _mm256_set1_epi32(c->nz - 2));
  __m256 fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(i));
  __m256 fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(j));
  __m256 fz = _mm256_sub_ps(z, _mm256_cvtepi32_ps(k));
  __m256i base = _mm256_add_epi32(
      _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(k, _mm256_set1_epi32(c->ny)), j),
                         _mm256_set1_epi32(c->nx)), i);
  int idx[8] __attribute__((aligned(32)));
  float v[8][8] __attribute__((aligned(32)));
  if (c->sdf) {
    _mm256_store_si256((__m256i *)idx, base);
    const size_t sy = (size_t)c->nx, sz = (size_t)c->nx * c->ny;
    for (int l = 0; l < 8; ++l) {
      if (!(need >> l & 1)) {
        for (int a = 0; a < 8; ++a) v[a][l] = 0.f;
        continue;
      }
      const float *p = c->sdf + (size_t)idx[l];
      v[0][l] = p[0]; v[1][l] = p[1]; v[2][l] = p[sy]; v[3][l] = p[sy + 1];
      v[4][l] = p[sz]; v[5][l] = p[sz + 1]; v[6][l] = p[sz + sy]; v[7][l] = p[sz + sy + 1];
    }
  } else {
    /* Blocks: the table entry and the offset in the block per lane (vertex_block). */
    const __m256i seven = _mm256_set1_epi32(7);
    const __m256i entry = _mm256_add_epi32(
        _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(_mm256_srli_epi32(k, 3),
                                                               _mm256_set1_epi32(c->by)),
                                            _mm256_srli_epi32(j, 3)),
                           _mm256_set1_epi32(c->bx)),
        _mm256_srli_epi32(i, 3));
    const __m256i local = _mm256_add_epi32(
        _mm256_add_epi32(_mm256_mullo_epi32(_mm256_and_si256(k, seven), _mm256_set1_epi32(81)),
                         _mm256_mullo_epi32(_mm256_and_si256(j, seven), _mm256_set1_epi32(9))),
        _mm256_and_si256(i, seven));
    int ei[8] __attribute__((aligned(32)));
    _mm256_store_si256((__m256i *)idx, local);
    _mm256_store_si256((__m256i *)ei, entry);
    for (int l = 0; l < 8; ++l) {
      if (!(need >> l & 1)) {
        for (int a = 0; a < 8; ++a) v[a][l] = 0.f;
        continue;
      }
      const float *p = c->sdf_pool + (size_t)c->sdf_table[ei[l]] * 729 + (size_t)idx[l];
      v[0][l] = p[0]; v[1][l] = p[1]; v[2][l] = p[9]; v[3][l] = p[10];
      v[4][l] = p[81]; v[5][l] = p[82]; v[6][l] = p[90]; v[7][l] = p[91];
    }
  }
  __m256 c00 = v8_lerp(_mm256_load_ps(v[0]), _mm256_load_ps(v[1]), fx);
  __m256 c10 = v8_lerp(_mm256_load_ps(v[2]), _mm256_load_ps(v[3]), fx);
  __m256 c01 = v8_lerp(_mm256_load_ps(v[4]), _mm256_load_ps(v[5]), fx);
  __m256 c11 = v8_lerp(_mm256_load_ps(v[6]), _mm256_load_ps(v[7]), fx);
  __m256 s = v8_lerp(v8_lerp(c00, c10, fy), v8_lerp(c01, c11, fy), fz);
  return _mm256_blendv_ps(_mm256_set1_ps(c->trunc), s, in);
}

typedef struct {
  float ox[8], oy[8], oz[8], dx[8], dy[8], dz[8], inv_dn[8], t[8], t1[8], T[8], W[8], WT[8],
      tp[8], sp[8], cp[8], gp[8], hp[8];
} Lanes __attribute__((aligned(32)));

static int v8_fill(Source *src, const Ctx *c, Lanes *L, int l, long *r, int *steps, int *extra) {
  Ray q;
  if (!src->next(src, &q)) {
    L->ox[l] = L->oy[l] = L->oz[l] = L->dx[l] = L->dy[l] = L->dz[l] = 0.f;
    L->t[l] = 1.f; L->t1[l] = 0.f; L->T[l] = 0.f; L->hp[l] = 0.f; L->inv_dn[l] = 0.f;
    return 0;
  }
  const float iv = c->inv_vox;
  L->ox[l] = q.px * iv; L->oy[l] = q.py * iv; L->oz[l] = q.pz * iv;
  L->dx[l] = q.dx * iv; L->dy[l] = q.dy * iv; L->dz[l] = q.dz * iv;
  L->inv_dn[l] = q.inv_dn; L->t[l] = q.t; L->t1[l] = q.t1;
  L->T[l] = 1.f; L->W[l] = 0.f; L->WT[l] = 0.f; L->hp[l] = 0.f;
  L->tp[l] = L->sp[l] = L->cp[l] = L->gp[l] = 0.f;
  r[l] = q.r; steps[l] = 0; extra[l] = q.extra_steps;
  return 1;
}

static void march_v8(const Ctx *c, Source *src) {
  Lanes L;
  long r[8];
  int steps[8], extra[8], live = 0;
  for (int l = 0; l < 8; ++l) live |= v8_fill(src, c, &L, l, r, steps, extra) << l;
  const __m256 beta = _mm256_set1_ps(c->beta), inv_beta = _mm256_set1_ps(c->inv_beta);
  const __m256 band = _mm256_set1_ps(c->band), zero = _mm256_setzero_ps();
  const __m256 one = _mm256_set1_ps(1.f), half = _mm256_set1_ps(0.5f);
  const __m256 sign = _mm256_set1_ps(-0.f);
  const __m256i cxm = _mm256_set1_epi32(c->cx - 1), cym = _mm256_set1_epi32(c->cy - 1);
  const __m256i czm = _mm256_set1_epi32(c->cz - 1);
  const __m256 cxf = _mm256_set1_ps((float)(c->cx - 1)), cyf = _mm256_set1_ps((float)(c->cy - 1));
  const __m256 czf = _mm256_set1_ps((float)(c->cz - 1));
  while (live) {
    const __m256 t = _mm256_load_ps(L.t);
    const __m256 x = _mm256_fmadd_ps(t, _mm256_load_ps(L.dx), _mm256_load_ps(L.ox));
    const __m256 y = _mm256_fmadd_ps(t, _mm256_load_ps(L.dy), _mm256_load_ps(L.oy));
    const __m256 z = _mm256_fmadd_ps(t, _mm256_load_ps(L.dz), _mm256_load_ps(L.oz));
    /* Skip grid: the cell holding the point, clamped into the grid (as skip_at). */
    __m256i ci = _mm256_min_epi32(_mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(x, zero), cxf)), cxm);
    __m256i cj = _mm256_min_epi32(_mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(y, zero), cyf)), cym);
    __m256i ck = _mm256_min_epi32(_mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(z, zero), czf)), czm);
    __m256i cell = _mm256_add_epi32(
        _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(ck, _mm256_set1_epi32(c->cy)), cj),
                           _mm256_set1_epi32(c->cx)), ci);
    int cidx[8] __attribute__((aligned(32)));
    float kf[8] __attribute__((aligned(32)));
    _mm256_store_si256((__m256i *)cidx, cell);
    int jump = 0, need = 0;
    int centry[8] __attribute__((aligned(32)));
    if (c->skip_table) {  /* Blocks: cidx becomes the offset in the block, centry its entry. */
      const __m256i seven = _mm256_set1_epi32(7);
      _mm256_store_si256((__m256i *)centry, _mm256_add_epi32(
          _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(_mm256_srli_epi32(ck, 3),
                                                                 _mm256_set1_epi32(c->ky)),
                                              _mm256_srli_epi32(cj, 3)),
                             _mm256_set1_epi32(c->kx)),
          _mm256_srli_epi32(ci, 3)));
      _mm256_store_si256((__m256i *)cidx, _mm256_or_si256(
          _mm256_or_si256(_mm256_slli_epi32(_mm256_and_si256(ck, seven), 6),
                          _mm256_slli_epi32(_mm256_and_si256(cj, seven), 3)),
          _mm256_and_si256(ci, seven)));
    }
    for (int l = 0; l < 8; ++l) {
      int kk = c->skip_table
                   ? c->skip_pool[((size_t)c->skip_table[centry[l]] << 9) | (size_t)cidx[l]]
                   : c->skip[(size_t)cidx[l]];
      kf[l] = (float)kk;
      if (kk >= 2) jump |= 1 << l;
    }
    const __m256 hp = _mm256_load_ps(L.hp);
    need = (_mm256_movemask_ps(hp) | ~jump) & live & 0xff;
    __m256 s = _mm256_set1_ps(c->trunc), cc = one, g = zero;
    if (need) {
      s = v8_sdf(c, x, y, z, need);
      /* Logistic terms of s: c = sigmoid(s / beta), g = s c - beta softplus(s / beta). */
      const __m256 u = _mm256_mul_ps(s, inv_beta);
      const __m256 e = v8_exp_neg(_mm256_or_ps(_mm256_andnot_ps(sign, u), sign));
      const __m256 inv = _mm256_div_ps(one, _mm256_add_ps(one, e));
      const __m256 pos = _mm256_cmp_ps(u, zero, _CMP_GE_OQ);
      cc = _mm256_blendv_ps(_mm256_mul_ps(e, inv), inv, pos);
      g = _mm256_fmsub_ps(s, cc, _mm256_mul_ps(beta, _mm256_add_ps(_mm256_max_ps(u, zero),
                                                                     v8_log1p_unit(e))));
      /* Segment from the previous sample to here, where there is one and it is in band. */
      const __m256 sp = _mm256_load_ps(L.sp), cp = _mm256_load_ps(L.cp);
      const __m256 opac = _mm256_and_ps(hp, _mm256_or_ps(_mm256_cmp_ps(s, band, _CMP_LT_OQ),
                                                         _mm256_cmp_ps(sp, band, _CMP_LT_OQ)));
      if (_mm256_movemask_ps(opac)) {
        const __m256 tp = _mm256_load_ps(L.tp), gp = _mm256_load_ps(L.gp);
        __m256 T = _mm256_load_ps(L.T);
        __m256 alpha = _mm256_div_ps(_mm256_sub_ps(cp, cc),
                                     _mm256_max_ps(cp, _mm256_set1_ps(1e-10f)));
        alpha = _mm256_and_ps(_mm256_min_ps(_mm256_max_ps(alpha, zero), one), opac);
        const __m256 w = _mm256_mul_ps(T, alpha);
        const __m256 ds = _mm256_sub_ps(sp, s);
        const __m256 mass = _mm256_max_ps(_mm256_sub_ps(cp, cc), _mm256_set1_ps(1e-12f));
        __m256 frac = _mm256_div_ps(_mm256_sub_ps(sp, _mm256_div_ps(_mm256_sub_ps(gp, g), mass)), ds);
        frac = _mm256_min_ps(_mm256_max_ps(frac, zero), one);
        const __m256 ok = _mm256_and_ps(_mm256_cmp_ps(w, _mm256_set1_ps(1e-7f), _CMP_GT_OQ),
                                        _mm256_cmp_ps(ds, _mm256_mul_ps(_mm256_set1_ps(1e-4f), beta), _CMP_GT_OQ));
        frac = _mm256_blendv_ps(half, frac, ok);
        _mm256_store_ps(L.W, _mm256_add_ps(_mm256_load_ps(L.W), w));
        _mm256_store_ps(L.WT, _mm256_fmadd_ps(w, _mm256_fmadd_ps(frac, _mm256_sub_ps(t, tp), tp),
                                              _mm256_load_ps(L.WT)));
        _mm256_store_ps(L.T, _mm256_mul_ps(T, _mm256_sub_ps(one, alpha)));
      }
    }
    /* Finished lanes: write out and refill. */
    const __m256 T = _mm256_load_ps(L.T);
    int done = _mm256_movemask_ps(_mm256_or_ps(_mm256_cmp_ps(t, _mm256_load_ps(L.t1), _CMP_GE_OQ),
                                               _mm256_cmp_ps(T, _mm256_set1_ps(c->t_min), _CMP_LE_OQ)));
    done &= live;
    int cut = 0;
    if (*src->cut < INFINITY) {  /* beyond_cut, for the lanes not done anyway */
      const __m256 k = _mm256_set1_ps(*src->cut);
      cut = _mm256_movemask_ps(_mm256_and_ps(
          _mm256_cmp_ps(t, k, _CMP_GE_OQ),
          _mm256_cmp_ps(_mm256_load_ps(L.WT), _mm256_mul_ps(k, _mm256_load_ps(L.W)), _CMP_GE_OQ)));
      cut &= live & ~done;
      done |= cut;
    }
    /* The next step from here: a jump over empty cells, or a sphere-tracing / band step. */
    const __m256 inv_dn = _mm256_load_ps(L.inv_dn);
    const __m256 jm = _mm256_castsi256_ps(_mm256_cmpgt_epi32(
        _mm256_and_si256(_mm256_set1_epi32(jump), _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128)),
        _mm256_setzero_si256()));
    const __m256 t_jump = _mm256_fmadd_ps(_mm256_mul_ps(_mm256_sub_ps(_mm256_load_ps(kf), one),
                                                        _mm256_set1_ps(c->vox)), inv_dn, t);
    __m256 dl = _mm256_mul_ps(_mm256_set1_ps(c->gain), _mm256_sub_ps(s, _mm256_set1_ps(c->margin)));
    dl = _mm256_min_ps(_mm256_max_ps(dl, _mm256_set1_ps(c->band_step)), _mm256_set1_ps(c->max_step));
    const __m256 t_march = _mm256_min_ps(_mm256_fmadd_ps(dl, inv_dn, t), _mm256_load_ps(L.t1));
    _mm256_store_ps(L.t, _mm256_blendv_ps(t_march, t_jump, jm));
    _mm256_store_ps(L.hp, _mm256_andnot_ps(jm, _mm256_castsi256_ps(_mm256_set1_epi32(-1))));
    _mm256_store_ps(L.tp, t);
    _mm256_store_ps(L.sp, s);
    _mm256_store_ps(L.cp, cc);
    _mm256_store_ps(L.gp, g);
    for (int l = 0; l < 8; ++l) {
      if (!(live >> l & 1)) continue;
      if (!(done >> l & 1)) { ++steps[l]; continue; }
      src->finish(src, r[l], L.W[l], L.WT[l], steps[l] + extra[l], cut >> l & 1);
      if (!v8_fill(src, c, &L, l, r, steps, extra)) live &= ~(1 << l);
    }
  }
}
#endif  /* NSK_AVX2 */

/* This build's marcher: 8 lanes with AVX2, PACKET interleaved scalar rays otherwise. */
static void march(const Ctx *c, Source *src) {
#if NSK_AVX2
  march_v8(c, src);
#else
  march_scalar(c, src);
#endif
}

/* Renders job->n_poses x (height x width) rays; `rays` holds the camera-frame directions of
   the pixels in row-major order (z = 1). Pixels are processed in tiles of tile x tile pixels.
   With `tiles` (per tile: the mean camera ray's x, y and the largest distance of a pixel ray
   from it), each tile's ray bundle is first marched by cone_start, and each pixel's ray
   starts at that depth; with tiles == NULL every ray starts at t_near. Work units
   [u_begin, u_end) index tile * n_poses + pose. out_steps (optional) receives the per-ray
   step count, the tile's cone steps spread over its pixels. */
void NSK_FN(render_depth)(const MarchParams *p, const RenderJob *job, float *out_depth,
                          float *out_acc, int32_t *out_steps, long u_begin, long u_end) {
  Ctx ctx;
  make_ctx(&ctx, p, job);
  const int width = job->width, height = job->height, n_poses = job->n_poses;
  const int tile = job->tile < 1 ? 1 : job->tile;
  const int tw = (width + tile - 1) / tile, th = (height + tile - 1) / tile;
  const long total = (long)n_poses * tw * th;
  if (u_end > total) u_end = total;
  Cursor cur = {{next_ray, image_finish, &NO_CUT}, &ctx, job->poses, job->rays, job->tiles,
                u_begin, u_end, n_poses, (long)width * height, width, tile, tw, 0, 0, 0, 0, 1,
                0, 0.f, 0.f, 0.f, 0.f, job->poses, 0, out_depth, out_acc, out_steps};
  march(&ctx, &cur.src);
}

/* out_min[g] for pose groups [g_begin, g_end) (group g: poses [g * group, (g + 1) * group)):
   the minimum, over the images of the group's poses, of the value the CBF reads from a pixel
   (depth_max where nothing is hit or beyond depth_max, 0 nearer than depth_min), equal to that
   of the full render_depth images; or bound[g] where that minimum is not below it (bound NULL:
   depth_max). One branch and bound runs over the tiles of all the group's images together, so
   a camera whose tiles cannot beat the best depth of another (or the bound) renders nothing.
   out_rays[g]: rays rendered. Returns 0, or -1 where the tile list could not be allocated. */
int NSK_FN(render_min_depth)(const MarchParams *p, const RenderJob *job, int group,
                             const float *bound, float depth_min, float depth_max,
                             float hit_opacity, float *out_min, int64_t *out_rays,
                             long g_begin, long g_end) {
  Ctx ctx;
  make_ctx(&ctx, p, job);
  const int width = job->width, height = job->height;
  const int tile = job->tile < 1 ? 1 : job->tile;
  const int tw = (width + tile - 1) / tile, th = (height + tile - 1) / tile;
  const int n_tiles = tw * th;
  if (group < 1) group = 1;
  /* On the heap: one tile per pixel of a large image would not fit a thread's stack. */
  TileBound *order = (TileBound *)malloc(sizeof(TileBound) * (size_t)n_tiles * group);
  if (!order) return -1;
  for (long g = g_begin; g < g_end; ++g) {
    const double *poses = job->poses + 16 * group * g;
    /* A bound at or beyond depth_max bounds nothing: the search starts as without one. */
    const float b = bound && bound[g] < depth_max ? bound[g] : depth_max;
    MinCursor m = {{min_next, min_finish, NULL}, &ctx, poses, poses, job->rays, order,
                   n_tiles * group, 0, width, height, tile, tw, 0, 0, 0, 0, 0, 0.f, 0.f, 0.f,
                   0.f, b, INFINITY, depth_min, depth_max, hit_opacity, 0};
    /* As after finding a ray of depth b (min_finish): rays that can only end beyond it stop. */
    if (b < depth_max) m.cut = b * (1.f + 1e-5f);
    m.src.cut = &m.cut;
    /* A tile whose start is at least t_stop has a bound (min_next) at or beyond b >= best,
       and never renders: its cone march stops there and it is not listed. Every listed tile
       has its exact start, so the rays rendered are those of the full search. */
    const float t_stop = 1.0001f * (b > depth_min ? b : depth_min);
    int cone_steps = 0, listed = 0;
    for (int k = 0; k < group; ++k) {
      const double *X = poses + 16 * k;
      const float px = (float)X[3] - ctx.ox, py = (float)X[7] - ctx.oy,
                  pz = (float)X[11] - ctx.oz;
      for (int tl = 0; tl < n_tiles; ++tl) {
        const float t0 = tile_start(&ctx, X, job->tiles, tl, px, py, pz, t_stop, &cone_steps);
        if (t0 >= t_stop) continue;
        TileBound *o = &order[listed++];
        o->tile = tl;
        o->pose = k;
        o->t0 = t0;
      }
    }
    m.n_tiles = listed;
    qsort(order, (size_t)listed, sizeof(TileBound), cmp_bound);
    march(&ctx, &m.src);
    out_min[g] = m.best;
    if (out_rays) out_rays[g] = m.rays_rendered;
  }
  free(order);
  return 0;
}
