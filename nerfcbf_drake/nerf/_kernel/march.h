/* The render kernel's entry points, compiled twice from march_impl.h: once for the baseline
   ISA (march_scalar.c) and once for AVX2 + FMA (march_avx2.c, x86 only); module.c picks one
   at run time. */
#ifndef NSK_MARCH_H
#define NSK_MARCH_H

#include <stdint.h>

/* The ray marcher's settings (fast_render.FastDepthRenderer.march_settings names each). */
typedef struct {
  double origin[3];         /* world position of grid vertex (0, 0, 0), m */
  double voxel_size;        /* grid spacing, m */
  double beta;              /* logistic scale of the NeuS opacity, m */
  double truncation;        /* SDF read outside the grid, m */
  double t_near, t_far;     /* z-depth range of every ray, m */
  double band_step;         /* fixed step near the surface, m */
  double gain;              /* sphere-tracing step = gain * (sdf - margin) */
  double min_transmittance; /* a ray stops below this transmittance */
  double margin;            /* sphere tracing aims this far short of the surface, m */
  double max_step;          /* longest step inside active cells, m */
  double band;              /* SDF below which a cell is active, m */
} MarchParams;

/* Projective TSDF fusion settings (train.fuse_frames). */
typedef struct {
  double origin[3], voxel_size, truncation, max_weight, fx, fy, cx, cy, depth_min;
  double free_depth; /* > 0: a no-return (+inf) pixel is free space up to this z-depth */
  int free_unseen_only; /* 1: ...only for vertices of weight 0 (nothing observed them yet) */
  /* The arrays are a tile of a larger grid (nerf.blocks.fuse_blocks): their vertex (0, 0, 0)
     is vertex offset (i, j, k) of a grid of full (nx, ny, nz) vertices at origin, so each
     vertex is computed exactly as in that grid's own fusion. offset 0 and full = the arrays'
     shape: the arrays are the grid. */
  int offset[3], full[3];
  /* > 0: the frame's farthest z-depth to fuse (its farthest return or free_depth, plus one
     truncation), known to the caller: the kernel then does not scan the image for it. */
  double far;
} FuseParams;

/* One image render: n_poses x (height x width) rays, work units [u_begin, u_end) of
   tile * n_poses + pose. tiles may be NULL (every ray starts at t_near); out_steps too. */
typedef struct {
  const float *sdf;     /* dense (nz, ny, nx) vertex SDF, or NULL with the block tables */
  const uint8_t *skip;  /* dense (nz-1, ny-1, nx-1) skip grid, or NULL likewise */
  /* Block storage (nerf.blocks.RenderBlocks), used where sdf is NULL: 8x8x8 blocks of
     vertices (sdf_table, (ceil(nz/8), ceil(ny/8), ceil(nx/8)) slots into sdf_pool, each
     slot 9^3 values: the block and the first layer of its +x, +y, +z neighbours, so a cell's
     corners are in one slot) and of cells (skip_table over the (nz-1, ny-1, nx-1) cells,
     slots of 8^3 values into skip_pool); every slot is valid (constant blocks share one), so
     a read is one table fetch and the loads of the dense grid. */
  const int32_t *sdf_table, *skip_table;
  const float *sdf_pool;
  const uint8_t *skip_pool;
  int nx, ny, nz;
  const double *poses;
  int n_poses;
  const float *rays;
  int width, height, tile;
  const float *tiles;
} RenderJob;

#define NSK_DECLARE(isa)                                                                    \
  void render_depth_##isa(const MarchParams *p, const RenderJob *job, float *out_depth,     \
                          float *out_acc, int32_t *out_steps, long u_begin, long u_end);    \
  int render_min_depth_##isa(const MarchParams *p, const RenderJob *job, int group,        \
                             const float *bound, float depth_min, float depth_max,          \
                             float hit_opacity, float *out_min, int64_t *out_rays,          \
                             long g_begin, long g_end);                                     \
  void fuse_depth_##isa(float *sdf, float *weight, int nx, int ny, int nz,                  \
                        const FuseParams *fp, int width, int height, const float *depth,    \
                        const double *X);

NSK_DECLARE(scalar)
#if defined(__x86_64__) || defined(__i386__)
#define NSK_HAVE_AVX2 1
NSK_DECLARE(avx2)
#endif

#endif
