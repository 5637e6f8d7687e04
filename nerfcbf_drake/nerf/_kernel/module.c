/* nerfcbf_drake.nerf._nskernel: the render kernel as a CPython extension.

   Arguments arrive as buffers (numpy arrays) and are checked here: dtype, shape, C order,
   writability and sizes, each failure a TypeError or ValueError naming the argument. The
   marcher's settings are read by name from an object (kernel.MarchSettings) into a struct.
   Each call releases the GIL while it computes, so the Python threads of kernel.py split
   a render over cores and a mapping thread keeps running meanwhile.

   CPU dispatch: march_avx2.c holds the whole kernel compiled for AVX2 + FMA, march_scalar.c
   the same source for the baseline ISA. The AVX2 build runs where __builtin_cpu_supports
   reports both features, unless a call asks for isa="scalar". */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <limits.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "march.h"

static int cpu_has_avx2 = 0; /* set at import */

/* ---- argument checking ------------------------------------------------------------------ */

#define MAX_VIEWS 8

typedef struct {
  const char *fn; /* the Python function, for messages */
  Py_buffer views[MAX_VIEWS];
  int n;
} Args;

static void release(Args *a) {
  for (int i = 0; i < a->n; ++i) PyBuffer_Release(&a->views[i]);
  a->n = 0;
}

static const char *dtype_name(char kind, Py_ssize_t size) {
  switch (kind) {
    case 'f': return size == 4 ? "float32" : size == 8 ? "float64" : size == 2 ? "float16" : "float";
    case 'u': return size == 1 ? "uint8" : size == 2 ? "uint16" : size == 4 ? "uint32" : "uint64";
    case 'i': return size == 1 ? "int8" : size == 2 ? "int16" : size == 4 ? "int32" : "int64";
    case 'b': return "bool";
    default: return "non-numeric";
  }
}

/* The dtype kind ('f', 'i', 'u', 'b', or 0) of a native-order buffer format string. */
static char format_kind(const char *fmt) {
  if (!fmt) return 'u'; /* PEP 3118: NULL means unsigned bytes */
  const uint16_t probe = 1;
  const int little = *(const uint8_t *)&probe == 1;
  if (*fmt == '@' || *fmt == '=' || (little ? *fmt == '<' : (*fmt == '>' || *fmt == '!')))
    ++fmt;
  if (fmt[0] == 0 || fmt[1] != 0) return 0;
  switch (fmt[0]) {
    case 'e': case 'f': case 'd': return 'f';
    case 'b': case 'h': case 'i': case 'l': case 'q': case 'n': return 'i';
    case 'B': case 'H': case 'I': case 'L': case 'Q': case 'N': return 'u';
    case '?': return 'b';
    default: return 0;
  }
}

static PyObject *shape_string(const Py_buffer *v) {
  PyObject *s = PyUnicode_FromString("(");
  for (int d = 0; s && d < v->ndim; ++d) {
    PyObject *part = PyUnicode_FromFormat(d + 1 < v->ndim || v->ndim > 1 ? "%zd%s" : "%zd,%s",
                                          v->shape[d], d + 1 < v->ndim ? ", " : "");
    if (!part) { Py_DECREF(s); return NULL; }
    PyObject *joined = PyUnicode_Concat(s, part);
    Py_DECREF(s);
    Py_DECREF(part);
    s = joined;
  }
  if (!s) return NULL;
  PyObject *close = PyUnicode_FromString(")");
  PyObject *out = close ? PyUnicode_Concat(s, close) : NULL;
  Py_DECREF(s);
  Py_XDECREF(close);
  return out;
}

/* Gets a C-contiguous buffer of the given dtype and number of dimensions; returns its view
   (owned by `a`) or NULL with a TypeError / ValueError naming the argument. */
static Py_buffer *get_array(Args *a, PyObject *obj, const char *name, char kind,
                            Py_ssize_t itemsize, int ndim, int writable) {
  if (a->n >= MAX_VIEWS) {
    PyErr_SetString(PyExc_SystemError, "_nskernel: too many array arguments");
    return NULL;
  }
  const char *want = dtype_name(kind, itemsize);
  if (!PyObject_CheckBuffer(obj)) {
    PyErr_Format(PyExc_TypeError, "%s: %s must be a %s array, got %.100s", a->fn, name, want,
                 Py_TYPE(obj)->tp_name);
    return NULL;
  }
  Py_buffer *v = &a->views[a->n];
  if (PyObject_GetBuffer(obj, v, PyBUF_STRIDES | PyBUF_FORMAT) < 0) return NULL;
  ++a->n;
  const char got_kind = format_kind(v->format);
  if (got_kind != kind || v->itemsize != itemsize) {
    PyErr_Format(PyExc_TypeError, "%s: %s must be a %s array, got %s (buffer format '%s')",
                 a->fn, name, want, dtype_name(got_kind, v->itemsize),
                 v->format ? v->format : "B");
    return NULL;
  }
  if (v->ndim != ndim) {
    PyObject *shape = shape_string(v);
    if (shape)
      PyErr_Format(PyExc_ValueError, "%s: %s must have %d dimensions, got shape %U", a->fn,
                   name, ndim, shape);
    Py_XDECREF(shape);
    return NULL;
  }
  if (!PyBuffer_IsContiguous(v, 'C')) {
    PyErr_Format(PyExc_ValueError,
                 "%s: %s must be C-contiguous (numpy.ascontiguousarray), got strided data",
                 a->fn, name);
    return NULL;
  }
  if (writable && v->readonly) {
    PyErr_Format(PyExc_ValueError, "%s: %s is written to but is read-only", a->fn, name);
    return NULL;
  }
  return v;
}

/* ValueError unless v's shape equals `want` (entries < 0 match anything). */
static int check_shape(const Args *a, const Py_buffer *v, const char *name,
                       const Py_ssize_t *want) {
  for (int d = 0; d < v->ndim; ++d)
    if (want[d] >= 0 && v->shape[d] != want[d]) {
      PyObject *got = shape_string(v);
      PyObject *exp = PyUnicode_FromString("(");
      for (int e = 0; exp && e < v->ndim; ++e) {
        PyObject *part = want[e] >= 0
                             ? PyUnicode_FromFormat("%zd", want[e])
                             : PyUnicode_FromString("any");
        PyObject *sep = PyUnicode_FromString(e + 1 < v->ndim ? ", " : (v->ndim == 1 ? ",)" : ")"));
        PyObject *t1 = part ? PyUnicode_Concat(exp, part) : NULL;
        Py_DECREF(exp);
        exp = t1 && sep ? PyUnicode_Concat(t1, sep) : NULL;
        Py_XDECREF(t1);
        Py_XDECREF(part);
        Py_XDECREF(sep);
      }
      if (got && exp)
        PyErr_Format(PyExc_ValueError, "%s: %s has shape %U, expected %U", a->fn, name, got,
                     exp);
      Py_XDECREF(got);
      Py_XDECREF(exp);
      return -1;
    }
  return 0;
}

/* x as Python's repr writes it (the shortest string that reads back as x). */
static void shortest(double x, char *out, size_t size) {
  char *s = PyOS_double_to_string(x, 'r', 0, 0, NULL);
  PyOS_snprintf(out, size, "%s", s ? s : "?");
  if (s) PyMem_Free(s);
}

/* A finite double from a Python number; `lo` / `hi` bound it (NAN: no bound; strict: > lo). */
static int get_number(const char *fn, PyObject *obj, const char *name, double lo, int strict,
                      double hi, double *out) {
  double x = PyFloat_AsDouble(obj);
  if (x == -1.0 && PyErr_Occurred()) {
    PyErr_Clear();
    PyErr_Format(PyExc_TypeError, "%s: %s must be a number, got %.100s", fn, name,
                 Py_TYPE(obj)->tp_name);
    return -1;
  }
  if (!isfinite(x) || (!isnan(lo) && (strict ? !(x > lo) : !(x >= lo))) ||
      (!isnan(hi) && !(x <= hi))) {
    char got[40], l[40], h[40];
    shortest(x, got, sizeof got);
    shortest(lo, l, sizeof l);
    shortest(hi, h, sizeof h);
    if (!isnan(lo) && !isnan(hi))
      PyErr_Format(PyExc_ValueError, "%s: %s = %s must be finite and in %s%s, %s]", fn, name,
                   got, strict ? "(" : "[", l, h);
    else if (!isnan(lo))
      PyErr_Format(PyExc_ValueError, "%s: %s = %s must be finite and %s %s", fn, name, got,
                   strict ? ">" : ">=", l);
    else
      PyErr_Format(PyExc_ValueError, "%s: %s = %s must be finite", fn, name, got);
    return -1;
  }
  *out = x;
  return 0;
}

static int get_origin(const char *fn, PyObject *obj, const char *name, double *out) {
  PyObject *seq = PySequence_Fast(obj, "");
  if (!seq || PySequence_Fast_GET_SIZE(seq) != 3) {
    Py_XDECREF(seq);
    PyErr_Clear();
    PyErr_Format(PyExc_TypeError, "%s: %s must be a sequence of 3 numbers (x, y, z)", fn,
                 name);
    return -1;
  }
  static const char *axes[3] = {"[0]", "[1]", "[2]"};
  for (int i = 0; i < 3; ++i) {
    char label[96];
    PyOS_snprintf(label, sizeof label, "%s%s", name, axes[i]);
    if (get_number(fn, PySequence_Fast_GET_ITEM(seq, i), label, NAN, 0, NAN, &out[i]) < 0) {
      Py_DECREF(seq);
      return -1;
    }
  }
  Py_DECREF(seq);
  return 0;
}

/* The marcher's settings, read by attribute name from `settings`, with their ranges. */
static int get_march_params(const char *fn, PyObject *settings, MarchParams *p) {
  static const struct {
    const char *name;
    size_t offset;
    double lo;
    int strict;
    double hi;
  } fields[] = {
      {"voxel_size", offsetof(MarchParams, voxel_size), 0.0, 1, NAN},
      {"beta", offsetof(MarchParams, beta), 0.0, 1, NAN},
      {"truncation", offsetof(MarchParams, truncation), 0.0, 1, NAN},
      {"t_near", offsetof(MarchParams, t_near), 0.0, 0, NAN},
      {"t_far", offsetof(MarchParams, t_far), 0.0, 0, NAN},
      {"band_step", offsetof(MarchParams, band_step), 0.0, 1, NAN},
      {"gain", offsetof(MarchParams, gain), 0.0, 1, NAN},
      {"min_transmittance", offsetof(MarchParams, min_transmittance), 0.0, 0, 1.0},
      {"margin", offsetof(MarchParams, margin), NAN, 0, NAN},
      {"max_step", offsetof(MarchParams, max_step), 0.0, 1, NAN},
      {"band", offsetof(MarchParams, band), NAN, 0, NAN},
  };
  char label[96];
  PyObject *origin = PyObject_GetAttrString(settings, "origin");
  if (!origin) goto missing;
  PyOS_snprintf(label, sizeof label, "settings.origin");
  const int bad = get_origin(fn, origin, label, p->origin);
  Py_DECREF(origin);
  if (bad) return -1;
  for (size_t i = 0; i < sizeof fields / sizeof fields[0]; ++i) {
    PyObject *v = PyObject_GetAttrString(settings, fields[i].name);
    if (!v) goto missing;
    PyOS_snprintf(label, sizeof label, "settings.%s", fields[i].name);
    const int err = get_number(fn, v, label, fields[i].lo, fields[i].strict, fields[i].hi,
                               (double *)((char *)p + fields[i].offset));
    Py_DECREF(v);
    if (err) return -1;
  }
  if (p->max_step < p->band_step) {
    PyErr_Format(PyExc_ValueError, "%s: settings.max_step must be >= settings.band_step", fn);
    return -1;
  }
  return 0;
missing:
  if (PyErr_ExceptionMatches(PyExc_AttributeError)) {
    PyErr_Clear();
    PyErr_Format(PyExc_TypeError,
                 "%s: settings must be a kernel.MarchSettings (missing attribute), got %.100s",
                 fn, Py_TYPE(settings)->tp_name);
  }
  return -1;
}

/* Which build a call runs: isa None / "auto" (AVX2 where the CPU has it), "scalar", "avx2". */
static int choose_avx2(const char *fn, const char *isa) {
  if (!isa || strcmp(isa, "auto") == 0) return cpu_has_avx2;
  if (strcmp(isa, "scalar") == 0) return 0;
  if (strcmp(isa, "avx2") == 0) {
    if (!cpu_has_avx2) {
      PyErr_Format(PyExc_ValueError, "%s: isa='avx2' but this CPU (or build) has no AVX2+FMA",
                   fn);
      return -1;
    }
    return 1;
  }
  PyErr_Format(PyExc_ValueError, "%s: isa must be 'auto', 'avx2' or 'scalar', got '%s'", fn,
               isa);
  return -1;
}

/* The grid, poses, rays and tile bundles shared by both render calls, checked. */
static int get_render_job(Args *a, PyObject *sdf_o, PyObject *skip_o, PyObject *poses_o,
                          PyObject *rays_o, int width, int height, int tile,
                          PyObject *bundles_o, RenderJob *job) {
  Py_buffer *sdf = get_array(a, sdf_o, "sdf", 'f', 4, 3, 0);
  if (!sdf) return -1;
  if (sdf->shape[0] < 2 || sdf->shape[1] < 2 || sdf->shape[2] < 2) {
    PyErr_Format(PyExc_ValueError, "%s: sdf must have at least 2 vertices per axis", a->fn);
    return -1;
  }
  if (sdf->shape[0] * sdf->shape[1] * sdf->shape[2] > INT_MAX) {
    PyErr_Format(PyExc_ValueError, "%s: sdf has more than 2^31 vertices", a->fn);
    return -1;
  }
  const Py_ssize_t cells[3] = {sdf->shape[0] - 1, sdf->shape[1] - 1, sdf->shape[2] - 1};
  Py_buffer *skip = get_array(a, skip_o, "skip", 'u', 1, 3, 0);
  if (!skip || check_shape(a, skip, "skip (one value per cell of sdf)", cells) < 0) return -1;
  Py_buffer *poses = get_array(a, poses_o, "poses", 'f', 8, 3, 0);
  const Py_ssize_t pose_shape[3] = {-1, 4, 4};
  if (!poses || check_shape(a, poses, "poses", pose_shape) < 0) return -1;
  if (poses->shape[0] > INT_MAX) {
    PyErr_Format(PyExc_ValueError, "%s: too many poses", a->fn);
    return -1;
  }
  if (width < 1 || height < 1 || tile < 1) {
    PyErr_Format(PyExc_ValueError, "%s: width, height and tile must be >= 1, got %d, %d, %d",
                 a->fn, width, height, tile);
    return -1;
  }
  Py_buffer *rays = get_array(a, rays_o, "rays", 'f', 4, 2, 0);
  const Py_ssize_t ray_shape[2] = {(Py_ssize_t)width * height, 3};
  if (!rays || check_shape(a, rays, "rays (width * height camera rays)", ray_shape) < 0)
    return -1;
  job->tiles = NULL;
  if (bundles_o != Py_None) {
    Py_buffer *b = get_array(a, bundles_o, "bundles", 'f', 4, 2, 0);
    const Py_ssize_t n_tiles = (Py_ssize_t)((width + tile - 1) / tile) * ((height + tile - 1) / tile);
    const Py_ssize_t b_shape[2] = {n_tiles, 3};
    if (!b || check_shape(a, b, "bundles (one row per pixel tile)", b_shape) < 0) return -1;
    job->tiles = (const float *)b->buf;
  }
  job->sdf = (const float *)sdf->buf;
  job->skip = (const uint8_t *)skip->buf;
  job->nz = (int)sdf->shape[0];
  job->ny = (int)sdf->shape[1];
  job->nx = (int)sdf->shape[2];
  job->poses = (const double *)poses->buf;
  job->n_poses = (int)poses->shape[0];
  job->rays = (const float *)rays->buf;
  job->width = width;
  job->height = height;
  job->tile = tile;
  return 0;
}

static int check_range(const char *fn, Py_ssize_t begin, Py_ssize_t end, Py_ssize_t total,
                       const char *what) {
  if (begin < 0 || begin > end || end > total) {
    PyErr_Format(PyExc_ValueError, "%s: need 0 <= begin <= end <= %zd (%s), got [%zd, %zd)",
                 fn, total, what, begin, end);
    return -1;
  }
  return 0;
}

/* ---- the Python functions ---------------------------------------------------------------- */

PyDoc_STRVAR(render_depth_doc,
"render_depth(sdf, skip, settings, poses, rays, width, height, tile, bundles, out_depth,\n"
"             out_acc, out_steps=None, begin=0, end=-1, isa=None)\n"
"--\n\n"
"Renders expected z-depth and opacity of poses x (height x width) rays into out_depth,\n"
"out_acc ((N, width * height) float32; depth inf where nothing was hit), for the work units\n"
"[begin, end) (unit = tile index * N + pose; end -1: all). sdf (nz, ny, nx) float32, skip\n"
"(nz-1, ny-1, nx-1) uint8, poses (N, 4, 4) float64 X_WC, rays (width * height, 3) float32,\n"
"bundles (n_tiles, 3) float32 or None, out_steps (N, width * height) int32 or None.\n"
"settings: a kernel.MarchSettings. isa: None/'auto', 'avx2' or 'scalar'.");

static PyObject *py_render_depth(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"sdf", "skip", "settings", "poses", "rays", "width", "height",
                          "tile", "bundles", "out_depth", "out_acc", "out_steps", "begin",
                          "end", "isa", NULL};
  PyObject *sdf, *skip, *settings, *poses, *rays, *bundles, *out_depth_o, *out_acc_o;
  PyObject *out_steps_o = Py_None;
  int width, height, tile;
  Py_ssize_t begin = 0, end = -1;
  const char *isa = NULL;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOiiiOOO|Onnz:render_depth", names, &sdf,
                                   &skip, &settings, &poses, &rays, &width, &height, &tile,
                                   &bundles, &out_depth_o, &out_acc_o, &out_steps_o, &begin,
                                   &end, &isa))
    return NULL;
  Args a = {"render_depth", {{0}}, 0};
  MarchParams p;
  RenderJob job;
  int32_t *out_steps = NULL;
  const int avx2 = choose_avx2(a.fn, isa);
  if (avx2 < 0 || get_march_params(a.fn, settings, &p) < 0 ||
      get_render_job(&a, sdf, skip, poses, rays, width, height, tile, bundles, &job) < 0)
    goto fail;
  const Py_ssize_t img[2] = {job.n_poses, (Py_ssize_t)width * height};
  Py_buffer *out_depth = get_array(&a, out_depth_o, "out_depth", 'f', 4, 2, 1);
  if (!out_depth || check_shape(&a, out_depth, "out_depth", img) < 0) goto fail;
  Py_buffer *out_acc = get_array(&a, out_acc_o, "out_acc", 'f', 4, 2, 1);
  if (!out_acc || check_shape(&a, out_acc, "out_acc", img) < 0) goto fail;
  if (out_steps_o != Py_None) {
    Py_buffer *s = get_array(&a, out_steps_o, "out_steps", 'i', 4, 2, 1);
    if (!s || check_shape(&a, s, "out_steps", img) < 0) goto fail;
    out_steps = (int32_t *)s->buf;
  }
  const Py_ssize_t total = (Py_ssize_t)job.n_poses * ((width + tile - 1) / tile) *
                           ((height + tile - 1) / tile);
  if (end == -1) end = total;
  if (check_range(a.fn, begin, end, total, "units = tiles x poses") < 0) goto fail;
  Py_BEGIN_ALLOW_THREADS
#ifdef NSK_HAVE_AVX2
  if (avx2)
    render_depth_avx2(&p, &job, (float *)out_depth->buf, (float *)out_acc->buf, out_steps,
                      (long)begin, (long)end);
  else
#endif
    render_depth_scalar(&p, &job, (float *)out_depth->buf, (float *)out_acc->buf, out_steps,
                        (long)begin, (long)end);
  Py_END_ALLOW_THREADS
  release(&a);
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

PyDoc_STRVAR(render_min_depth_doc,
"render_min_depth(sdf, skip, settings, poses, rays, width, height, tile, bundles,\n"
"                 depth_min, depth_max, hit_opacity, out_min, out_rays=None, begin=0,\n"
"                 end=-1, isa=None, group=1, bound=None)\n"
"--\n\n"
"For pose groups [begin, end) (end -1: all; group g holds poses [g * group, (g + 1) * group),\n"
"N a multiple of group), the minimum over the group's images of the value the CBF reads from\n"
"a pixel (depth_max where nothing is hit or beyond depth_max, 0 nearer than depth_min), by one\n"
"branch and bound over the pixel tiles of the group's images, into out_min ((N / group,)\n"
"float32); where bound ((N / group,) float32 or None) is given, bound[g] instead wherever the\n"
"minimum is not below it (the search starts from it). out_rays ((N / group,) int64 or None)\n"
"receives the rays rendered per group. Other arguments as render_depth. Raises MemoryError if\n"
"the tile list cannot be allocated.");

static PyObject *py_render_min_depth(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"sdf", "skip", "settings", "poses", "rays", "width", "height",
                          "tile", "bundles", "depth_min", "depth_max", "hit_opacity",
                          "out_min", "out_rays", "begin", "end", "isa", "group", "bound",
                          NULL};
  PyObject *sdf, *skip, *settings, *poses, *rays, *bundles, *dmin_o, *dmax_o, *hit_o;
  PyObject *out_min_o, *out_rays_o = Py_None, *bound_o = Py_None;
  int width, height, tile, group = 1;
  Py_ssize_t begin = 0, end = -1;
  const char *isa = NULL;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOiiiOOOOO|OnnziO:render_min_depth", names,
                                   &sdf, &skip, &settings, &poses, &rays, &width, &height,
                                   &tile, &bundles, &dmin_o, &dmax_o, &hit_o, &out_min_o,
                                   &out_rays_o, &begin, &end, &isa, &group, &bound_o))
    return NULL;
  if (group < 1) {
    PyErr_Format(PyExc_ValueError, "render_min_depth: group must be >= 1, got %d", group);
    return NULL;
  }
  Args a = {"render_min_depth", {{0}}, 0};
  MarchParams p;
  RenderJob job;
  double depth_min, depth_max, hit_opacity;
  int64_t *out_rays = NULL;
  const float *bound = NULL;
  const int avx2 = choose_avx2(a.fn, isa);
  if (avx2 < 0 || get_march_params(a.fn, settings, &p) < 0 ||
      get_number(a.fn, dmin_o, "depth_min", 0.0, 0, NAN, &depth_min) < 0 ||
      get_number(a.fn, dmax_o, "depth_max", depth_min, 0, NAN, &depth_max) < 0 ||
      get_number(a.fn, hit_o, "hit_opacity", 0.0, 1, 1.0, &hit_opacity) < 0 ||
      get_render_job(&a, sdf, skip, poses, rays, width, height, tile, bundles, &job) < 0)
    goto fail;
  if (job.n_poses % group != 0) {
    PyErr_Format(PyExc_ValueError, "%s: %d poses do not split into groups of %d", a.fn,
                 job.n_poses, group);
    goto fail;
  }
  const Py_ssize_t n_groups = job.n_poses / group;
  const Py_ssize_t per_group[1] = {n_groups};
  Py_buffer *out_min = get_array(&a, out_min_o, "out_min", 'f', 4, 1, 1);
  if (!out_min || check_shape(&a, out_min, "out_min", per_group) < 0) goto fail;
  if (out_rays_o != Py_None) {
    Py_buffer *r = get_array(&a, out_rays_o, "out_rays", 'i', 8, 1, 1);
    if (!r || check_shape(&a, r, "out_rays", per_group) < 0) goto fail;
    out_rays = (int64_t *)r->buf;
  }
  if (bound_o != Py_None) {
    Py_buffer *b = get_array(&a, bound_o, "bound", 'f', 4, 1, 0);
    if (!b || check_shape(&a, b, "bound", per_group) < 0) goto fail;
    bound = (const float *)b->buf;
    for (Py_ssize_t g = 0; g < n_groups; ++g)
      if (isnan(bound[g])) {
        PyErr_Format(PyExc_ValueError, "%s: bound[%zd] is NaN", a.fn, g);
        goto fail;
      }
  }
  if (end == -1) end = n_groups;
  if (check_range(a.fn, begin, end, n_groups, "pose groups") < 0) goto fail;
  int status;
  Py_BEGIN_ALLOW_THREADS
#ifdef NSK_HAVE_AVX2
  if (avx2)
    status = render_min_depth_avx2(&p, &job, group, bound, (float)depth_min,
                                   (float)depth_max, (float)hit_opacity,
                                   (float *)out_min->buf, out_rays, (long)begin, (long)end);
  else
#endif
    status = render_min_depth_scalar(&p, &job, group, bound, (float)depth_min,
                                     (float)depth_max, (float)hit_opacity,
                                     (float *)out_min->buf, out_rays, (long)begin, (long)end);
  Py_END_ALLOW_THREADS
  release(&a);
  if (status != 0) return PyErr_NoMemory();
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

PyDoc_STRVAR(fuse_depth_doc,
"fuse_depth(sdf, weight, depth, X_WC, *, origin, voxel_size, truncation, max_weight, fx, fy,\n"
"           cx, cy, depth_min, free_depth=0, isa=None)\n"
"--\n\n"
"Projective truncated-SDF fusion of one z-depth frame ((h, w) float32, inf / 0 invalid) at\n"
"camera pose X_WC ((4, 4) float64) into sdf and weight ((nz, ny, nx) float32, in place; a\n"
"running mean with weights capped at max_weight). origin: world position of vertex\n"
"(0, 0, 0); fx, fy, cx, cy: the frame's intrinsics (pixel centres at integer + 0.5).\n"
"free_depth > 0: a pixel with no return (+inf) is free space up to that z-depth.");

static PyObject *py_fuse_depth(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"sdf", "weight", "depth", "X_WC", "origin", "voxel_size",
                          "truncation", "max_weight", "fx", "fy", "cx", "cy", "depth_min",
                          "free_depth", "isa", NULL};
  PyObject *sdf_o, *weight_o, *depth_o, *X_o, *origin_o = NULL;
  PyObject *vals[9] = {NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL};
  const char *isa = NULL;
  /* The settings are keyword-only; the C API makes those optional, so check them here. */
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOO|$OOOOOOOOOOz:fuse_depth", names, &sdf_o,
                                   &weight_o, &depth_o, &X_o, &origin_o, &vals[0], &vals[1],
                                   &vals[2], &vals[3], &vals[4], &vals[5], &vals[6], &vals[7],
                                   &vals[8], &isa))
    return NULL;
  for (int i = 4; i < 13; ++i)
    if ((i == 4 ? origin_o : vals[i - 5]) == NULL) {
      PyErr_Format(PyExc_TypeError, "fuse_depth: missing keyword argument '%s'", names[i]);
      return NULL;
    }
  Args a = {"fuse_depth", {{0}}, 0};
  FuseParams fp;
  const int avx2 = choose_avx2(a.fn, isa);
  if (avx2 < 0 || get_origin(a.fn, origin_o, "origin", fp.origin) < 0 ||
      get_number(a.fn, vals[0], "voxel_size", 0.0, 1, NAN, &fp.voxel_size) < 0 ||
      get_number(a.fn, vals[1], "truncation", 0.0, 1, NAN, &fp.truncation) < 0 ||
      get_number(a.fn, vals[2], "max_weight", 0.0, 1, NAN, &fp.max_weight) < 0 ||
      get_number(a.fn, vals[3], "fx", 0.0, 1, NAN, &fp.fx) < 0 ||
      get_number(a.fn, vals[4], "fy", 0.0, 1, NAN, &fp.fy) < 0 ||
      get_number(a.fn, vals[5], "cx", NAN, 0, NAN, &fp.cx) < 0 ||
      get_number(a.fn, vals[6], "cy", NAN, 0, NAN, &fp.cy) < 0 ||
      get_number(a.fn, vals[7], "depth_min", 0.0, 0, NAN, &fp.depth_min) < 0)
    goto fail;
  fp.free_depth = 0.0;
  if (vals[8] && get_number(a.fn, vals[8], "free_depth", 0.0, 0, NAN, &fp.free_depth) < 0)
    goto fail;
  Py_buffer *sdf = get_array(&a, sdf_o, "sdf", 'f', 4, 3, 1);
  if (!sdf) goto fail;
  Py_buffer *weight = get_array(&a, weight_o, "weight", 'f', 4, 3, 1);
  if (!weight || check_shape(&a, weight, "weight (the shape of sdf)", sdf->shape) < 0)
    goto fail;
  Py_buffer *depth = get_array(&a, depth_o, "depth", 'f', 4, 2, 0);
  if (!depth) goto fail;
  if (depth->shape[0] < 1 || depth->shape[1] < 1 || depth->shape[0] * depth->shape[1] > INT_MAX) {
    PyErr_Format(PyExc_ValueError, "%s: depth must be a non-empty image", a.fn);
    goto fail;
  }
  Py_buffer *X = get_array(&a, X_o, "X_WC", 'f', 8, 2, 0);
  const Py_ssize_t four[2] = {4, 4};
  if (!X || check_shape(&a, X, "X_WC", four) < 0) goto fail;
  const int nz = (int)sdf->shape[0], ny = (int)sdf->shape[1], nx = (int)sdf->shape[2];
  const int h = (int)depth->shape[0], w = (int)depth->shape[1];
  Py_BEGIN_ALLOW_THREADS
#ifdef NSK_HAVE_AVX2
  if (avx2)
    fuse_depth_avx2((float *)sdf->buf, (float *)weight->buf, nx, ny, nz, &fp, w, h,
                    (const float *)depth->buf, (const double *)X->buf);
  else
#endif
    fuse_depth_scalar((float *)sdf->buf, (float *)weight->buf, nx, ny, nz, &fp, w, h,
                      (const float *)depth->buf, (const double *)X->buf);
  Py_END_ALLOW_THREADS
  release(&a);
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

/* Chessboard (L-inf) distance in cells to the nearest nonzero cell of `active`, capped at
   `cap`: the classic two-pass raster scan over the 26-neighbourhood, exact for this metric.
   Integer code: one build serves every CPU. */
static void chessboard_distance(const uint8_t *active, int nx, int ny, int nz, int cap,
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

PyDoc_STRVAR(chessboard_distance_doc,
"chessboard_distance(active, cap, out)\n"
"--\n\n"
"out[c] = L-inf distance in cells from cell c to the nearest nonzero cell of active, capped\n"
"at cap (1..255); active and out: (nz, ny, nx) uint8 arrays of the same shape.");

static PyObject *py_chessboard_distance(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"active", "cap", "out", NULL};
  PyObject *active_o, *out_o;
  int cap;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OiO:chessboard_distance", names, &active_o,
                                   &cap, &out_o))
    return NULL;
  Args a = {"chessboard_distance", {{0}}, 0};
  if (cap < 1 || cap > 255) {
    PyErr_Format(PyExc_ValueError, "%s: cap must be in [1, 255], got %d", a.fn, cap);
    return NULL;
  }
  Py_buffer *active = get_array(&a, active_o, "active", 'u', 1, 3, 0);
  if (!active) goto fail;
  Py_buffer *out = get_array(&a, out_o, "out", 'u', 1, 3, 1);
  if (!out || check_shape(&a, out, "out (the shape of active)", active->shape) < 0) goto fail;
  if (active->shape[0] * active->shape[1] * active->shape[2] > INT_MAX) {
    PyErr_Format(PyExc_ValueError, "%s: active has more than 2^31 cells", a.fn);
    goto fail;
  }
  const int nz = (int)active->shape[0], ny = (int)active->shape[1], nx = (int)active->shape[2];
  Py_BEGIN_ALLOW_THREADS
  chessboard_distance((const uint8_t *)active->buf, nx, ny, nz, cap, (uint8_t *)out->buf);
  Py_END_ALLOW_THREADS
  release(&a);
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

PyDoc_STRVAR(kernel_info_doc,
"kernel_info()\n"
"--\n\n"
"Which builds this extension holds and which one runs by default: a dict with\n"
"'compiled' (tuple of ISA names), 'cpu_avx2_fma' (bool) and 'default_isa'.");

static PyObject *py_kernel_info(PyObject *self, PyObject *noargs) {
  (void)self;
  (void)noargs;
#ifdef NSK_HAVE_AVX2
  PyObject *compiled = Py_BuildValue("(ss)", "scalar", "avx2");
#else
  PyObject *compiled = Py_BuildValue("(s)", "scalar");
#endif
  if (!compiled) return NULL;
  PyObject *info = Py_BuildValue("{sNsOss}", "compiled", compiled, "cpu_avx2_fma",
                                 cpu_has_avx2 ? Py_True : Py_False, "default_isa",
                                 cpu_has_avx2 ? "avx2" : "scalar");
  return info;
}

static PyMethodDef methods[] = {
    {"render_depth", (PyCFunction)(void (*)(void))py_render_depth,
     METH_VARARGS | METH_KEYWORDS, render_depth_doc},
    {"render_min_depth", (PyCFunction)(void (*)(void))py_render_min_depth,
     METH_VARARGS | METH_KEYWORDS, render_min_depth_doc},
    {"fuse_depth", (PyCFunction)(void (*)(void))py_fuse_depth, METH_VARARGS | METH_KEYWORDS,
     fuse_depth_doc},
    {"chessboard_distance", (PyCFunction)(void (*)(void))py_chessboard_distance,
     METH_VARARGS | METH_KEYWORDS, chessboard_distance_doc},
    {"kernel_info", py_kernel_info, METH_NOARGS, kernel_info_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_nskernel",
    "The compiled render kernel of nerfcbf_drake.nerf (use it through nerf.kernel).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__nskernel(void) {
#if defined(NSK_HAVE_AVX2) && (defined(__GNUC__) || defined(__clang__))
  __builtin_cpu_init();
  cpu_has_avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#endif
  return PyModule_Create(&module);
}
