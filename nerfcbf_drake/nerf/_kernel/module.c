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
#include <stdlib.h>
#include <string.h>

#include "march.h"

static int cpu_has_avx2 = 0; /* set at import */

/* ---- argument checking ------------------------------------------------------------------ */

#define MAX_VIEWS 12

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
/* A block table's entries, each a slot of a pool of n_slots blocks. */
static int check_slots(const Args *a, const Py_buffer *table, Py_ssize_t n_slots,
                       const char *name) {
  const int32_t *t = (const int32_t *)table->buf;
  const Py_ssize_t n = table->len / 4;
  for (Py_ssize_t q = 0; q < n; ++q)
    if (t[q] < 0 || t[q] >= n_slots) {
      PyErr_Format(PyExc_ValueError, "%s: %s entry %zd is %d, not a slot of its %zd-block pool",
                   a->fn, name, q, (int)t[q], n_slots);
      return -1;
    }
  return 0;
}

/* blocks = (shape (nz, ny, nx), sdf_table, sdf_pool, skip_table, skip_pool): see RenderJob. */
static int get_blocks(Args *a, PyObject *blocks_o, RenderJob *job) {
  PyObject *st_o, *sp_o, *kt_o, *kp_o;
  Py_ssize_t nz, ny, nx;
  if (!PyTuple_Check(blocks_o) ||
      !PyArg_ParseTuple(blocks_o, "(nnn)OOOO", &nz, &ny, &nx, &st_o, &sp_o, &kt_o, &kp_o)) {
    PyErr_Format(PyExc_TypeError, "%s: blocks must be (shape, sdf_table, sdf_pool, "
                 "skip_table, skip_pool)", a->fn);
    return -1;
  }
  if (nz < 2 || ny < 2 || nx < 2 || nz > INT_MAX - 8 || ny > INT_MAX - 8 || nx > INT_MAX - 8) {
    PyErr_Format(PyExc_ValueError, "%s: the block grid must have 2 to 2^31 - 9 vertices per "
                 "axis, got (%zd, %zd, %zd)", a->fn, nz, ny, nx);
    return -1;
  }
  const Py_ssize_t vt[3] = {(nz + 7) / 8, (ny + 7) / 8, (nx + 7) / 8};
  const Py_ssize_t ct[3] = {(nz + 6) / 8, (ny + 6) / 8, (nx + 6) / 8};
  const Py_ssize_t pool[4] = {-1, 8, 8, 8}, apron[4] = {-1, 9, 9, 9};
  Py_buffer *st = get_array(a, st_o, "sdf_table", 'i', 4, 3, 0);
  if (!st || check_shape(a, st, "sdf_table (one slot per 8^3 vertex block)", vt) < 0) return -1;
  Py_buffer *sp = get_array(a, sp_o, "sdf_pool", 'f', 4, 4, 0);
  if (!sp || check_shape(a, sp, "sdf_pool (9^3: a block and its +x, +y, +z layer)", apron) < 0)
    return -1;
  Py_buffer *kt = get_array(a, kt_o, "skip_table", 'i', 4, 3, 0);
  if (!kt || check_shape(a, kt, "skip_table (one slot per 8^3 cell block)", ct) < 0) return -1;
  Py_buffer *kp = get_array(a, kp_o, "skip_pool", 'u', 1, 4, 0);
  if (!kp || check_shape(a, kp, "skip_pool", pool) < 0) return -1;
  if (check_slots(a, st, sp->shape[0], "sdf_table") < 0 ||
      check_slots(a, kt, kp->shape[0], "skip_table") < 0)
    return -1;
  job->sdf = NULL;
  job->skip = NULL;
  job->sdf_table = (const int32_t *)st->buf;
  job->sdf_pool = (const float *)sp->buf;
  job->skip_table = (const int32_t *)kt->buf;
  job->skip_pool = (const uint8_t *)kp->buf;
  job->nz = (int)nz;
  job->ny = (int)ny;
  job->nx = (int)nx;
  return 0;
}

static int get_render_job(Args *a, PyObject *sdf_o, PyObject *skip_o, PyObject *blocks_o,
                          PyObject *poses_o, PyObject *rays_o, int width, int height, int tile,
                          PyObject *bundles_o, RenderJob *job) {
  job->sdf_table = job->skip_table = NULL;
  job->sdf_pool = NULL;
  job->skip_pool = NULL;
  if (sdf_o == Py_None) {
    if (blocks_o == Py_None) {
      PyErr_Format(PyExc_ValueError, "%s: give sdf and skip, or blocks", a->fn);
      return -1;
    }
    if (get_blocks(a, blocks_o, job) < 0) return -1;
  } else {
    if (blocks_o != Py_None) {
      PyErr_Format(PyExc_ValueError, "%s: give sdf and skip, or blocks, not both", a->fn);
      return -1;
    }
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
    if (!skip || check_shape(a, skip, "skip (one value per cell of sdf)", cells) < 0)
      return -1;
    job->sdf = (const float *)sdf->buf;
    job->skip = (const uint8_t *)skip->buf;
    job->nz = (int)sdf->shape[0];
    job->ny = (int)sdf->shape[1];
    job->nx = (int)sdf->shape[2];
  }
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
"             out_acc, out_steps=None, begin=0, end=-1, isa=None, blocks=None)\n"
"--\n\n"
"Renders expected z-depth and opacity of poses x (height x width) rays into out_depth,\n"
"out_acc ((N, width * height) float32; depth inf where nothing was hit), for the work units\n"
"[begin, end) (unit = tile index * N + pose; end -1: all). sdf (nz, ny, nx) float32, skip\n"
"(nz-1, ny-1, nx-1) uint8, poses (N, 4, 4) float64 X_WC, rays (width * height, 3) float32,\n"
"bundles (n_tiles, 3) float32 or None, out_steps (N, width * height) int32 or None.\n"
"settings: a kernel.MarchSettings. isa: None/'auto', 'avx2' or 'scalar'. blocks: with sdf\n"
"and skip None, the grid as 8^3 blocks: (shape (nz, ny, nx), sdf_table int32, sdf_pool\n"
"(n, 9, 9, 9) float32, skip_table int32, skip_pool (m, 8, 8, 8) uint8) (nerf.blocks).");

static PyObject *py_render_depth(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"sdf", "skip", "settings", "poses", "rays", "width", "height",
                          "tile", "bundles", "out_depth", "out_acc", "out_steps", "begin",
                          "end", "isa", "blocks", NULL};
  PyObject *sdf, *skip, *settings, *poses, *rays, *bundles, *out_depth_o, *out_acc_o;
  PyObject *out_steps_o = Py_None, *blocks = Py_None;
  int width, height, tile;
  Py_ssize_t begin = 0, end = -1;
  const char *isa = NULL;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOiiiOOO|OnnzO:render_depth", names, &sdf,
                                   &skip, &settings, &poses, &rays, &width, &height, &tile,
                                   &bundles, &out_depth_o, &out_acc_o, &out_steps_o, &begin,
                                   &end, &isa, &blocks))
    return NULL;
  Args a = {"render_depth", {{0}}, 0};
  MarchParams p;
  RenderJob job;
  int32_t *out_steps = NULL;
  const int avx2 = choose_avx2(a.fn, isa);
  if (avx2 < 0 || get_march_params(a.fn, settings, &p) < 0 ||
      get_render_job(&a, sdf, skip, blocks, poses, rays, width, height, tile, bundles, &job) < 0)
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
"                 end=-1, isa=None, group=1, bound=None, blocks=None)\n"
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
                          "blocks", NULL};
  PyObject *sdf, *skip, *settings, *poses, *rays, *bundles, *dmin_o, *dmax_o, *hit_o;
  PyObject *out_min_o, *out_rays_o = Py_None, *bound_o = Py_None, *blocks = Py_None;
  int width, height, tile, group = 1;
  Py_ssize_t begin = 0, end = -1;
  const char *isa = NULL;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOiiiOOOOO|OnnziOO:render_min_depth", names,
                                   &sdf, &skip, &settings, &poses, &rays, &width, &height,
                                   &tile, &bundles, &dmin_o, &dmax_o, &hit_o, &out_min_o,
                                   &out_rays_o, &begin, &end, &isa, &group, &bound_o,
                                   &blocks))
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
      get_render_job(&a, sdf, skip, blocks, poses, rays, width, height, tile, bundles, &job) < 0)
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
"           cx, cy, depth_min, free_depth=0, free_unseen_only=False, offset=(0, 0, 0),\n"
"           full=None, far=0, isa=None)\n"
"--\n\n"
"Projective truncated-SDF fusion of one z-depth frame ((h, w) float32, inf / 0 invalid) at\n"
"camera pose X_WC ((4, 4) float64) into sdf and weight ((nz, ny, nx) float32, in place; a\n"
"running mean with weights capped at max_weight). origin: world position of vertex\n"
"(0, 0, 0); fx, fy, cx, cy: the frame's intrinsics (pixel centres at integer + 0.5).\n"
"free_depth > 0: a pixel with no return (+inf) is free space up to that z-depth;\n"
"free_unseen_only: only for vertices of weight 0 (nothing observed them yet).\n"
"offset, full: the arrays are a tile of a grid of full (nx, ny, nz) vertices at origin,\n"
"their vertex (0, 0, 0) its vertex offset (i, j, k); each vertex fuses exactly as in that\n"
"grid (default: the arrays are the grid). far > 0: the frame's farthest z-depth to fuse\n"
"(its farthest return or free_depth, plus truncation), so the image is not scanned for it.");

/* Three ints (i, j, k) of at least `lo` each, e.g. a tile's offset or a grid's shape. */
static int get_index3(const char *fn, PyObject *obj, const char *name, int lo, int out[3]) {
  PyObject *seq = PySequence_Fast(obj, "");
  if (!seq || PySequence_Fast_GET_SIZE(seq) != 3) {
    Py_XDECREF(seq);
    PyErr_Clear();
    PyErr_Format(PyExc_TypeError, "%s: %s must be a sequence of 3 integers", fn, name);
    return -1;
  }
  for (int i = 0; i < 3; ++i) {
    const long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, i));
    if (v == -1 && PyErr_Occurred()) {
      Py_DECREF(seq);
      PyErr_Clear();
      PyErr_Format(PyExc_TypeError, "%s: %s must be a sequence of 3 integers", fn, name);
      return -1;
    }
    if (v < lo || v > INT_MAX / 2) {
      Py_DECREF(seq);
      PyErr_Format(PyExc_ValueError, "%s: %s[%d] = %ld is out of range (>= %d)", fn, name, i,
                   v, lo);
      return -1;
    }
    out[i] = (int)v;
  }
  Py_DECREF(seq);
  return 0;
}

static PyObject *py_fuse_depth(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"sdf", "weight", "depth", "X_WC", "origin", "voxel_size",
                          "truncation", "max_weight", "fx", "fy", "cx", "cy", "depth_min",
                          "free_depth", "free_unseen_only", "offset", "full", "far", "isa", NULL};
  PyObject *sdf_o, *weight_o, *depth_o, *X_o, *origin_o = NULL;
  PyObject *vals[10] = {NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL};
  PyObject *offset_o = NULL, *full_o = NULL, *far_o = NULL;
  const char *isa = NULL;
  /* The settings are keyword-only; the C API makes those optional, so check them here. */
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOO|$OOOOOOOOOOOOOOz:fuse_depth", names, &sdf_o,
                                   &weight_o, &depth_o, &X_o, &origin_o, &vals[0], &vals[1],
                                   &vals[2], &vals[3], &vals[4], &vals[5], &vals[6], &vals[7],
                                   &vals[8], &vals[9], &offset_o, &full_o, &far_o, &isa))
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
  fp.far = 0.0;
  if (far_o && far_o != Py_None && get_number(a.fn, far_o, "far", 0.0, 0, NAN, &fp.far) < 0)
    goto fail;
  fp.free_unseen_only = 0;
  if (vals[9]) {
    const int flag = PyObject_IsTrue(vals[9]);
    if (flag < 0) goto fail;
    fp.free_unseen_only = flag;
  }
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
  fp.offset[0] = fp.offset[1] = fp.offset[2] = 0;
  fp.full[0] = nx; fp.full[1] = ny; fp.full[2] = nz;
  if ((offset_o && offset_o != Py_None &&
       get_index3(a.fn, offset_o, "offset", 0, fp.offset) < 0) ||
      (full_o && full_o != Py_None && get_index3(a.fn, full_o, "full", 1, fp.full) < 0))
    goto fail;
  /* A tile may reach past the full grid (whole blocks): those vertices are never visited. */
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
   `cap`: the classic two-pass raster scan over the 26-neighbourhood, exact for this metric,
   arranged by rows so that the compiler vectorises it. In scan order a cell's 13
   predecessors are the 9 cells around it in the previous plane (final for this pass when
   the plane starts: their 3x3 minimum is taken once per plane), the 3 in the previous row
   (final when the row starts) and the previous cell of the row (a sequential sweep). The
   result is the cell-by-cell scan's, at a fraction of the cost. Integer code: one build
   serves every CPU. */
static inline uint8_t inc_sat(uint8_t v) { return (uint8_t)(v + (v < 255)); }
static inline uint8_t min_u8(uint8_t a, uint8_t b) { return a < b ? a : b; }

/* out = min over the (up to) 3 entries of `row` around each i, of length n. */
static void row_min3(const uint8_t *row, int n, uint8_t *out) {
  if (n == 1) {
    out[0] = row[0];
    return;
  }
  out[0] = min_u8(row[0], row[1]);
  for (int i = 1; i < n - 1; ++i) out[i] = min_u8(min_u8(row[i - 1], row[i]), row[i + 1]);
  out[n - 1] = min_u8(row[n - 2], row[n - 1]);
}

static int chessboard_distance(const uint8_t *active, int nx, int ny, int nz, int cap,
                               uint8_t *out) {
  const size_t sy = (size_t)nx, sz = (size_t)nx * ny, n = sz * nz;
  if (n == 0) return 0;
  uint8_t *rows = (uint8_t *)malloc(sz);  /* previous plane, 3-minimum along each row */
  uint8_t *plane = (uint8_t *)malloc(sz); /* ... and then along y: its 3x3 minimum */
  uint8_t *tmp = (uint8_t *)malloc((size_t)nx);
  if (!rows || !plane || !tmp) {
    free(rows);
    free(plane);
    free(tmp);
    return -1;
  }
  for (size_t a = 0; a < n; ++a) out[a] = active[a] ? 0 : (uint8_t)cap;
  for (int pass = 0; pass < 2; ++pass) {
    const int step = pass == 0 ? 1 : -1;
    for (int kk = 0; kk < nz; ++kk) {
      const int k = pass == 0 ? kk : nz - 1 - kk;
      uint8_t *P = out + (size_t)k * sz;
      if (kk > 0) {
        const uint8_t *Q = out + (size_t)(k - step) * sz;
        for (int j = 0; j < ny; ++j) row_min3(Q + j * sy, nx, rows + j * sy);
        for (int j = 0; j < ny; ++j) {
          const uint8_t *a = rows + (size_t)(j > 0 ? j - 1 : j) * sy;
          const uint8_t *b = rows + (size_t)j * sy;
          const uint8_t *c = rows + (size_t)(j < ny - 1 ? j + 1 : j) * sy;
          uint8_t *d = plane + (size_t)j * sy;
          for (int i = 0; i < nx; ++i) d[i] = min_u8(min_u8(a[i], b[i]), c[i]);
        }
        for (size_t a = 0; a < sz; ++a) P[a] = min_u8(P[a], inc_sat(plane[a]));
      }
      for (int jj = 0; jj < ny; ++jj) {
        const int j = pass == 0 ? jj : ny - 1 - jj;
        uint8_t *R = P + (size_t)j * sy;
        if (jj > 0) {
          row_min3(P + (size_t)(j - step) * sy, nx, tmp);
          for (int i = 0; i < nx; ++i) R[i] = min_u8(R[i], inc_sat(tmp[i]));
        }
        if (pass == 0)
          for (int i = 1; i < nx; ++i) R[i] = min_u8(R[i], inc_sat(R[i - 1]));
        else
          for (int i = nx - 2; i >= 0; --i) R[i] = min_u8(R[i], inc_sat(R[i + 1]));
      }
    }
  }
  free(rows);
  free(plane);
  free(tmp);
  return 0;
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
  int status;
  Py_BEGIN_ALLOW_THREADS
  status = chessboard_distance((const uint8_t *)active->buf, nx, ny, nz, cap,
                               (uint8_t *)out->buf);
  Py_END_ALLOW_THREADS
  if (status < 0) {
    PyErr_NoMemory();
    goto fail;
  }
  release(&a);
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

/* ---- render slots of a block grid (nerf.blocks.RenderBlocks.from_grid) -------------------
   Each listed block's 9^3 render slot: its vertices and the first layer of its +x, +y, +z
   neighbours (clamped to the grid), read as the renderer reads the dense grid (an allocated
   block's stored value, unobserved already solid in `solid`; a free block +t, an unknown one
   -t; the outer vertex layer of a closed face -t), and the activity of its 8^3 cells (the
   least of a cell's 8 corners at or below `band`). */
static int block_slots(const int64_t *slot, const uint8_t *state, int nbx, int nby, int nbz,
                       const float *solid, int64_t n_solid, const int64_t *blocks, int64_t n,
                       int nx, int ny, int nz, float t, float band, const int *closed,
                       int free_state, float *out, uint8_t *active) {
  enum { S = 9, C = 8 };
  for (int64_t b = 0; b < n; ++b) {
    const int64_t bz = blocks[3 * b], by = blocks[3 * b + 1], bx = blocks[3 * b + 2];
    if (bz < 0 || by < 0 || bx < 0 || bz >= nbz || by >= nby || bx >= nbx) return -2;
    float *o = out + (size_t)b * S * S * S;
    for (int dk = 0; dk < S; ++dk) {
      int k = (int)(bz * 8 + dk);
      if (k > nz - 1) k = nz - 1;
      for (int dj = 0; dj < S; ++dj) {
        int j = (int)(by * 8 + dj);
        if (j > ny - 1) j = ny - 1;
        for (int di = 0; di < S; ++di) {
          int i = (int)(bx * 8 + di);
          if (i > nx - 1) i = nx - 1;
          const size_t cell = ((size_t)(k >> 3) * nby + (size_t)(j >> 3)) * nbx + (size_t)(i >> 3);
          const int64_t s = slot[cell];
          float v;
          if (s >= 0) {
            if (s >= n_solid) return -3;
            v = solid[(size_t)s * 512 + ((size_t)(k & 7) * 8 + (size_t)(j & 7)) * 8 + (size_t)(i & 7)];
          } else {
            v = state[cell] == free_state ? t : -t;
          }
          if ((closed[0] && i == 0) || (closed[1] && i == nx - 1) || (closed[2] && j == 0) ||
              (closed[3] && j == ny - 1) || (closed[4] && k == 0) || (closed[5] && k == nz - 1))
            v = -t;
          o[(dk * S + dj) * S + di] = v;
        }
      }
    }
    uint8_t *a = active + (size_t)b * C * C * C;
    for (int ck = 0; ck < C; ++ck)
      for (int cj = 0; cj < C; ++cj)
        for (int ci = 0; ci < C; ++ci) {
          float m = o[(ck * S + cj) * S + ci];
          for (int c = 1; c < 8; ++c) {
            const float w = o[((ck + (c >> 2)) * S + cj + ((c >> 1) & 1)) * S + ci + (c & 1)];
            if (w < m) m = w;
          }
          a[(ck * C + cj) * C + ci] = m <= band;
        }
  }
  return 0;
}

PyDoc_STRVAR(block_slots_doc,
"block_slots(slot, state, solid, blocks, out, active, shape, truncation, band, closed,\n"
"            free_state)\n"
"--\n\n"
"Render slots of a block grid's blocks (nerf.blocks.RenderBlocks.from_grid): slot (nbz,\n"
"nby, nbx) int64 pool slots (-1: none), state (nbz, nby, nbx) uint8, solid (S, 8, 8, 8)\n"
"float32 stored values (unobserved made -truncation), blocks (K, 3) int64 (bz, by, bx);\n"
"out (K, 9, 9, 9) float32 and active (K, 8, 8, 8) uint8 are written. shape: (nx, ny, nz)\n"
"vertices; closed: six ints (x low, x high, y low, y high, z low, z high).");

static PyObject *py_block_slots(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"slot", "state", "solid", "blocks", "out", "active", "shape",
                          "truncation", "band", "closed", "free_state", NULL};
  PyObject *slot_o, *state_o, *solid_o, *blocks_o, *out_o, *active_o;
  int nx, ny, nz, free_state;
  float t, band;
  int closed[6];
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOO(iii)ff(iiiiii)i:block_slots", names,
                                   &slot_o, &state_o, &solid_o, &blocks_o, &out_o, &active_o,
                                   &nx, &ny, &nz, &t, &band, &closed[0], &closed[1],
                                   &closed[2], &closed[3], &closed[4], &closed[5],
                                   &free_state))
    return NULL;
  Args a = {"block_slots", {{0}}, 0};
  Py_buffer *slot = get_array(&a, slot_o, "slot", 'i', 8, 3, 0);
  if (!slot) goto fail;
  Py_buffer *state = get_array(&a, state_o, "state", 'u', 1, 3, 0);
  if (!state || check_shape(&a, state, "state (the shape of slot)", slot->shape) < 0) goto fail;
  Py_buffer *solid = get_array(&a, solid_o, "solid", 'f', 4, 4, 0);
  if (!solid) goto fail;
  Py_buffer *blocks = get_array(&a, blocks_o, "blocks", 'i', 8, 2, 0);
  if (!blocks) goto fail;
  Py_buffer *out = get_array(&a, out_o, "out", 'f', 4, 4, 1);
  if (!out) goto fail;
  Py_buffer *active = get_array(&a, active_o, "active", 'u', 1, 4, 1);
  if (!active) goto fail;
  const int64_t n = blocks->shape[0];
  if (blocks->shape[1] != 3 || out->shape[0] != n || out->shape[1] != 9 || out->shape[2] != 9 ||
      out->shape[3] != 9 || active->shape[0] != n || active->shape[1] != 8 ||
      active->shape[2] != 8 || active->shape[3] != 8 || solid->shape[1] != 8 ||
      solid->shape[2] != 8 || solid->shape[3] != 8) {
    PyErr_Format(PyExc_ValueError, "%s: blocks must be (K, 3), out (K, 9, 9, 9), active (K, 8, "
                 "8, 8) and solid (S, 8, 8, 8)", a.fn);
    goto fail;
  }
  const int nbz = (int)slot->shape[0], nby = (int)slot->shape[1], nbx = (int)slot->shape[2];
  if (nx < 2 || ny < 2 || nz < 2 || (nx + 7) / 8 != nbx || (ny + 7) / 8 != nby ||
      (nz + 7) / 8 != nbz) {
    PyErr_Format(PyExc_ValueError, "%s: shape (%d, %d, %d) does not fit the block table", a.fn,
                 nx, ny, nz);
    goto fail;
  }
  int status;
  Py_BEGIN_ALLOW_THREADS
  status = block_slots((const int64_t *)slot->buf, (const uint8_t *)state->buf, nbx, nby, nbz,
                       (const float *)solid->buf, solid->shape[0], (const int64_t *)blocks->buf,
                       n, nx, ny, nz, t, band, closed, free_state, (float *)out->buf,
                       (uint8_t *)active->buf);
  Py_END_ALLOW_THREADS
  if (status < 0) {
    PyErr_Format(PyExc_ValueError, "%s: %s", a.fn, status == -2 ? "a block lies outside the "
                 "table" : "a table entry points past the pool");
    goto fail;
  }
  release(&a);
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

/* ---- sparse gradients of the field's grids (nerf.sparse_grad) ---------------------------
   A training batch touches a few percent of a grid's vertices; autograd's dense gradient of
   grid_sample costs the whole grid per step. These keep a persistent dense accumulator that
   is zero except at the vertices listed in `touched` (each marked once in `mark`), so a
   step's cost follows the batch. Single-threaded; the GIL is released. */

/* Trilinear corners of a normalised coordinate g (x, y, z in [-1, 1]; align_corners=True,
   border padding, as torch's grid_sample): flat vertex indices, weights, and the weights'
   derivatives in g (zero along an axis where the border clips the coordinate). Returns 0
   for a non-finite coordinate (no corners). */
static int trilinear_corners(const float *g, const int n[3], int64_t idx[8], float w[8],
                             float dw[8][3]) {
  int lo[3], hi[3];
  float f[3], scale[3];
  for (int a = 0; a < 3; ++a) {
    if (!isfinite(g[a])) return 0;
    const float size = (float)(n[a] - 1);
    const float raw = (g[a] + 1.0f) * 0.5f * size;
    float u = raw < 0.0f ? 0.0f : (raw > size ? size : raw);
    const float fl = floorf(u);
    lo[a] = (int)fl;
    hi[a] = lo[a] + 1 < n[a] ? lo[a] + 1 : lo[a]; /* far edge: weight 0 on a repeat */
    f[a] = u - fl;
    scale[a] = (raw > 0.0f && raw < size) ? 0.5f * size : 0.0f;
  }
  const int64_t sy = n[0], sz = (int64_t)n[0] * n[1];
  for (int cz = 0; cz < 2; ++cz)
    for (int cy = 0; cy < 2; ++cy)
      for (int cx = 0; cx < 2; ++cx) {
        const int k = (cz * 2 + cy) * 2 + cx;
        const float wx = cx ? f[0] : 1.0f - f[0], wy = cy ? f[1] : 1.0f - f[1],
                    wz = cz ? f[2] : 1.0f - f[2];
        const float sx = cx ? 1.0f : -1.0f, sgy = cy ? 1.0f : -1.0f, sgz = cz ? 1.0f : -1.0f;
        idx[k] = (cz ? hi[2] : lo[2]) * sz + (cy ? hi[1] : lo[1]) * sy + (cx ? hi[0] : lo[0]);
        w[k] = wz * wy * wx;
        dw[k][0] = wz * wy * sx * scale[0];
        dw[k][1] = wz * sgy * wx * scale[1];
        dw[k][2] = sgz * wy * wx * scale[2];
      }
  return 1;
}

/* Marks vertex v and lists it, the first time (a caller whose marks and list disagree
   cannot make the list overrun its V entries). */
static inline void touch(uint8_t *mark, int32_t *touched, Py_ssize_t *count, Py_ssize_t V,
                         int64_t v) {
  if (!mark[v] && *count < V) {
    mark[v] = 1;
    touched[(*count)++] = (int32_t)v;
  }
}

static int check_count(const char *fn, Py_ssize_t count, Py_ssize_t V) {
  if (count < 0 || count > V) {
    PyErr_Format(PyExc_ValueError, "%s: count = %zd must be in [0, %zd] (the vertices)", fn,
                 count, V);
    return -1;
  }
  return 0;
}

/* The accumulator arguments every sparse-gradient function takes: grad (C, nz, ny, nx)
   float32, mark (nz, ny, nx) uint8, touched (nz*ny*nx,) int32 (written where
   `touched_writable`) and count in [0, V]. */
typedef struct {
  Py_buffer *grad;
  Py_ssize_t C, V, cells[3];
  float *acc;
  uint8_t *mark;
  int32_t *touched;
} Accumulator;

static int get_accumulator(Args *a, PyObject *grad_o, PyObject *mark_o, PyObject *touched_o,
                           Py_ssize_t count, int touched_writable, Accumulator *out) {
  Py_buffer *grad = get_array(a, grad_o, "grad", 'f', 4, 4, 1);
  if (!grad) return -1;
  out->grad = grad;
  out->C = grad->shape[0];
  for (int d = 0; d < 3; ++d) out->cells[d] = grad->shape[d + 1];
  out->V = out->cells[0] * out->cells[1] * out->cells[2];
  if (out->V > INT_MAX || out->V < 1 || out->C < 1) {
    PyErr_Format(PyExc_ValueError, "%s: grad must have 1 to 2^31 vertices per channel", a->fn);
    return -1;
  }
  Py_buffer *mark = get_array(a, mark_o, "mark", 'u', 1, 3, 1);
  if (!mark || check_shape(a, mark, "mark (grad's vertex shape)", out->cells) < 0) return -1;
  Py_buffer *touched = get_array(a, touched_o, "touched", 'i', 4, 1, touched_writable);
  const Py_ssize_t nv[1] = {out->V};
  if (!touched || check_shape(a, touched, "touched (one entry per vertex)", nv) < 0) return -1;
  if (check_count(a->fn, count, out->V) < 0) return -1;
  out->acc = (float *)grad->buf;
  out->mark = (uint8_t *)mark->buf;
  out->touched = (int32_t *)touched->buf;
  return 0;
}

PyDoc_STRVAR(grid_scatter_doc,
"grid_scatter(grad, mark, touched, count, g, grad_out, grid=None, grad_g=None) -> count\n"
"--\n\n"
"Adds the gradient of trilinear lookups (grid_sample: bilinear, border, align_corners) of a\n"
"(C, nz, ny, nx) grid at normalised coordinates g (N, 3) with output gradient grad_out\n"
"(N, C) into the float32 accumulator grad (C, nz, ny, nx); each vertex first reached is\n"
"marked in mark (nz, ny, nx) uint8 and appended to touched (nz*ny*nx,) int32 after its\n"
"first `count` entries. With grid (its values) and grad_g (N, 3), also writes the\n"
"gradient in g. Returns the new count.");

static PyObject *py_grid_scatter(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"grad", "mark", "touched", "count", "g", "grad_out", "grid",
                          "grad_g", NULL};
  PyObject *grad_o, *mark_o, *touched_o, *g_o, *go_o, *grid_o = Py_None, *gg_o = Py_None;
  Py_ssize_t count;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOnOO|OO:grid_scatter", names, &grad_o,
                                   &mark_o, &touched_o, &count, &g_o, &go_o, &grid_o, &gg_o))
    return NULL;
  Args a = {"grid_scatter", {{0}}, 0};
  Accumulator acc;
  if (get_accumulator(&a, grad_o, mark_o, touched_o, count, 1, &acc) < 0) goto fail;
  const Py_ssize_t C = acc.C, V = acc.V;
  Py_buffer *g = get_array(&a, g_o, "g", 'f', 4, 2, 0);
  const Py_ssize_t g_shape[2] = {-1, 3};
  if (!g || check_shape(&a, g, "g", g_shape) < 0) goto fail;
  const Py_ssize_t N = g->shape[0];
  Py_buffer *go = get_array(&a, go_o, "grad_out", 'f', 4, 2, 0);
  const Py_ssize_t go_shape[2] = {N, C};
  if (!go || check_shape(&a, go, "grad_out (N, C)", go_shape) < 0) goto fail;
  const float *grid_v = NULL;
  float *gg_v = NULL;
  if (grid_o != Py_None || gg_o != Py_None) {
    Py_buffer *grid = get_array(&a, grid_o, "grid", 'f', 4, 4, 0);
    if (!grid || check_shape(&a, grid, "grid (grad's shape)", acc.grad->shape) < 0) goto fail;
    Py_buffer *gg = get_array(&a, gg_o, "grad_g", 'f', 4, 2, 1);
    const Py_ssize_t gg_shape[2] = {N, 3};
    if (!gg || check_shape(&a, gg, "grad_g (N, 3)", gg_shape) < 0) goto fail;
    grid_v = (const float *)grid->buf;
    gg_v = (float *)gg->buf;
  }
  float *sum = acc.acc;
  uint8_t *mk = acc.mark;
  int32_t *tl = acc.touched;
  const float *gv = (const float *)g->buf, *gov = (const float *)go->buf;
  const int n[3] = {(int)acc.cells[2], (int)acc.cells[1], (int)acc.cells[0]}; /* x, y, z */
  Py_BEGIN_ALLOW_THREADS
  int64_t idx[8];
  float w[8], dw[8][3];
  for (Py_ssize_t p = 0; p < N; ++p) {
    const float *o = gov + p * C;
    float d[3] = {0.0f, 0.0f, 0.0f};
    if (trilinear_corners(gv + 3 * p, n, idx, w, dw)) {
      for (int k = 0; k < 8; ++k) {
        const int64_t v = idx[k];
        float along = 0.0f;
        for (Py_ssize_t c = 0; c < C; ++c) {
          sum[c * V + v] += w[k] * o[c];
          if (grid_v) along += grid_v[c * V + v] * o[c];
        }
        touch(mk, tl, &count, V, v);
        if (grid_v)
          for (int ax = 0; ax < 3; ++ax) d[ax] += along * dw[k][ax];
      }
    }
    if (gg_v)
      for (int ax = 0; ax < 3; ++ax) gg_v[3 * p + ax] = d[ax];
  }
  Py_END_ALLOW_THREADS
  release(&a);
  return PyLong_FromSsize_t(count);
fail:
  release(&a);
  return NULL;
}

PyDoc_STRVAR(index_scatter_doc,
"index_scatter(grad, mark, touched, count, index, values) -> count\n"
"--\n\n"
"Adds values (M, C) at flat vertex indices index (M,) int64 into the accumulator grad\n"
"(C, nz, ny, nx), marking and listing vertices as grid_scatter does. Returns the new count.");

static PyObject *py_index_scatter(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"grad", "mark", "touched", "count", "index", "values", NULL};
  PyObject *grad_o, *mark_o, *touched_o, *index_o, *values_o;
  Py_ssize_t count;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOnOO:index_scatter", names, &grad_o, &mark_o,
                                   &touched_o, &count, &index_o, &values_o))
    return NULL;
  Args a = {"index_scatter", {{0}}, 0};
  Accumulator acc;
  if (get_accumulator(&a, grad_o, mark_o, touched_o, count, 1, &acc) < 0) goto fail;
  const Py_ssize_t C = acc.C, V = acc.V;
  Py_buffer *index = get_array(&a, index_o, "index", 'i', 8, 1, 0);
  if (!index) goto fail;
  const Py_ssize_t M = index->shape[0];
  Py_buffer *values = get_array(&a, values_o, "values", 'f', 4, 2, 0);
  const Py_ssize_t v_shape[2] = {M, C};
  if (!values || check_shape(&a, values, "values (M, C)", v_shape) < 0) goto fail;
  const int64_t *ix = (const int64_t *)index->buf;
  for (Py_ssize_t i = 0; i < M; ++i)
    if (ix[i] < 0 || ix[i] >= V) {
      PyErr_Format(PyExc_ValueError, "%s: index[%zd] = %lld is outside the %zd vertices", a.fn,
                   i, (long long)ix[i], V);
      goto fail;
    }
  float *sum = acc.acc;
  uint8_t *mk = acc.mark;
  int32_t *tl = acc.touched;
  const float *val = (const float *)values->buf;
  Py_BEGIN_ALLOW_THREADS
  for (Py_ssize_t i = 0; i < M; ++i) {
    for (Py_ssize_t c = 0; c < C; ++c) sum[c * V + ix[i]] += val[i * C + c];
    touch(mk, tl, &count, V, ix[i]);
  }
  Py_END_ALLOW_THREADS
  release(&a);
  return PyLong_FromSsize_t(count);
fail:
  release(&a);
  return NULL;
}

/* ---- trilinear lookups of a block pool (nerf.block_field) ---------------------------------
   A virtual vertex grid stored in blocks of side^3 vertices: vertex (i, j, k) lives in pool
   slot slot[k / side][j / side][i / side] at local (k % side, j % side, i % side); a vertex
   whose block has no slot (-1) or a slot past the pool reads `fill`. With `clamp` (the SDF):
   a point outside the grid's [0, n - 1] reads `outside` with no gradient and the cell is
   the last one at the far faces; without (colour): corners past the grid read `fill`. */
static void block_lookup(const float *pool, Py_ssize_t C, Py_ssize_t S, int side,
                         const int64_t *slot, const int nb[3], const int n[3],
                         const float *points, Py_ssize_t N, const float origin[3],
                         float spacing, float fill, float outside, int clamp, float *out,
                         int64_t *flat, float *weight, float *jac) {
  const int64_t per = (int64_t)side * side * side;
  const int64_t V = (int64_t)S * per;
  for (Py_ssize_t p = 0; p < N; ++p) {
    float u[3];
    int inside = 1, finite = 1, near = 1;
    for (int a = 0; a < 3; ++a) {
      u[a] = (points[3 * p + a] - origin[a]) / spacing;
      if (!isfinite(u[a])) finite = 0;
      else if (!(u[a] >= 0.0f && u[a] <= (float)(n[a] - 1))) inside = 0;
      /* Beyond a cell of the grid every corner is outside (and the cast below stays in
         range): the point reads fill. */
      if (!(u[a] >= -1.0f && u[a] <= (float)n[a])) near = 0;
    }
    float *o = out + p * C;
    float *jp = jac ? jac + p * C * 3 : NULL;
    int64_t *fp = flat ? flat + p * 8 : NULL;
    float *wp = weight ? weight + p * 8 : NULL;
    if (!finite || (clamp && !inside) || !near) {
      for (Py_ssize_t c = 0; c < C; ++c) o[c] = clamp ? outside : fill;
      if (jp) memset(jp, 0, sizeof(float) * C * 3);
      if (fp) for (int k = 0; k < 8; ++k) fp[k] = -1;
      if (wp) memset(wp, 0, sizeof(float) * 8);
      continue;
    }
    int base[3];
    float f[3];
    for (int a = 0; a < 3; ++a) {
      float fl = floorf(u[a]);
      int b = (int)fl;
      if (clamp && b > n[a] - 2) b = n[a] - 2 > 0 ? n[a] - 2 : 0;
      base[a] = b;
      f[a] = u[a] - (float)b;
    }
    for (Py_ssize_t c = 0; c < C; ++c) o[c] = 0.0f;
    if (jp) memset(jp, 0, sizeof(float) * C * 3);
    for (int k = 0; k < 8; ++k) {
      const int cx = k & 1, cy = (k >> 1) & 1, cz = (k >> 2) & 1;
      const int i = base[0] + cx, j = base[1] + cy, kk = base[2] + cz;
      const float wx = cx ? f[0] : 1.0f - f[0], wy = cy ? f[1] : 1.0f - f[1],
                  wz = cz ? f[2] : 1.0f - f[2];
      const float w = (wx * wy) * wz;
      int64_t e = -1;
      if (i >= 0 && j >= 0 && kk >= 0 && i < n[0] && j < n[1] && kk < n[2]) {
        const int bx = i / side, by = j / side, bz = kk / side;
        if (bx < nb[0] && by < nb[1] && bz < nb[2]) {
          const int64_t s = slot[((int64_t)bz * nb[1] + by) * nb[0] + bx];
          if (s >= 0 && s < S)
            e = s * per + ((int64_t)(kk % side) * side + (j % side)) * side + (i % side);
        }
      }
      if (fp) fp[k] = e;
      if (wp) wp[k] = w;
      const float dx = (cx ? 1.0f : -1.0f) * wy * wz, dy = wx * (cy ? 1.0f : -1.0f) * wz,
                  dz = wx * wy * (cz ? 1.0f : -1.0f);
      for (Py_ssize_t c = 0; c < C; ++c) {
        const float v = e >= 0 ? pool[c * V + e] : fill;
        o[c] += w * v;
        if (jp) {
          jp[3 * c] += v * dx / spacing;
          jp[3 * c + 1] += v * dy / spacing;
          jp[3 * c + 2] += v * dz / spacing;
        }
      }
    }
  }
}

PyDoc_STRVAR(block_lookup_doc,
"block_lookup(pool, slot, points, origin, spacing, shape, fill, outside, clamp, out,\n"
"             flat=None, weight=None, jac=None)\n"
"--\n\n"
"Trilinear lookups of a block pool (nerf.block_field): pool (C, S, side, side, side)\n"
"float32, slot (nbz, nby, nbx) int64 table (-1: no slot; a slot >= S reads as none), points\n"
"(N, 3) float32 world points, origin (3 floats), spacing (m), shape (nx, ny, nz) vertices of\n"
"the virtual grid; a vertex without a slot reads fill; clamp: points outside the grid read\n"
"`outside` (the SDF), else corners outside read fill (colour). Writes out (N, C) and, where\n"
"given, flat (N, 8) int64 pool indices (-1: none), weight (N, 8) and jac (N, C, 3), the\n"
"derivative of out in the point.");

static PyObject *py_block_lookup(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"pool", "slot", "points", "origin", "spacing", "shape", "fill",
                          "outside", "clamp", "out", "flat", "weight", "jac", NULL};
  PyObject *pool_o, *slot_o, *points_o, *out_o, *flat_o = Py_None, *weight_o = Py_None,
           *jac_o = Py_None;
  float origin[3], spacing, fill, outside;
  int n[3], clamp;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOO(fff)f(iii)ffpO|OOO:block_lookup", names,
                                   &pool_o, &slot_o, &points_o, &origin[0], &origin[1],
                                   &origin[2], &spacing, &n[0], &n[1], &n[2], &fill, &outside,
                                   &clamp, &out_o, &flat_o, &weight_o, &jac_o))
    return NULL;
  Args a = {"block_lookup", {{0}}, 0};
  Py_buffer *pool = get_array(&a, pool_o, "pool", 'f', 4, 5, 0);
  if (!pool) goto fail;
  const Py_ssize_t C = pool->shape[0], S = pool->shape[1];
  const int side = (int)pool->shape[2];
  if (side < 1 || pool->shape[3] != side || pool->shape[4] != side || C < 1) {
    PyErr_Format(PyExc_ValueError, "%s: pool must be (C, S, side, side, side)", a.fn);
    goto fail;
  }
  Py_buffer *slot = get_array(&a, slot_o, "slot", 'i', 8, 3, 0);
  if (!slot) goto fail;
  const int nb[3] = {(int)slot->shape[2], (int)slot->shape[1], (int)slot->shape[0]};
  if (!(spacing > 0.0f) || n[0] < 2 || n[1] < 2 || n[2] < 2) {
    PyErr_Format(PyExc_ValueError, "%s: spacing must be > 0 and the grid at least 2 vertices "
                 "a side", a.fn);
    goto fail;
  }
  Py_buffer *points = get_array(&a, points_o, "points", 'f', 4, 2, 0);
  const Py_ssize_t p_shape[2] = {-1, 3};
  if (!points || check_shape(&a, points, "points", p_shape) < 0) goto fail;
  const Py_ssize_t N = points->shape[0];
  Py_buffer *out = get_array(&a, out_o, "out", 'f', 4, 2, 1);
  const Py_ssize_t o_shape[2] = {N, C};
  if (!out || check_shape(&a, out, "out (N, C)", o_shape) < 0) goto fail;
  int64_t *flat_v = NULL;
  float *weight_v = NULL, *jac_v = NULL;
  const Py_ssize_t e_shape[2] = {N, 8};
  if (flat_o != Py_None) {
    Py_buffer *flat = get_array(&a, flat_o, "flat", 'i', 8, 2, 1);
    if (!flat || check_shape(&a, flat, "flat (N, 8)", e_shape) < 0) goto fail;
    flat_v = (int64_t *)flat->buf;
  }
  if (weight_o != Py_None) {
    Py_buffer *weight = get_array(&a, weight_o, "weight", 'f', 4, 2, 1);
    if (!weight || check_shape(&a, weight, "weight (N, 8)", e_shape) < 0) goto fail;
    weight_v = (float *)weight->buf;
  }
  if (jac_o != Py_None) {
    Py_buffer *jac = get_array(&a, jac_o, "jac", 'f', 4, 3, 1);
    const Py_ssize_t j_shape[3] = {N, C, 3};
    if (!jac || check_shape(&a, jac, "jac (N, C, 3)", j_shape) < 0) goto fail;
    jac_v = (float *)jac->buf;
  }
  Py_BEGIN_ALLOW_THREADS
  block_lookup((const float *)pool->buf, C, S, side, (const int64_t *)slot->buf, nb, n,
               (const float *)points->buf, N, origin, spacing, fill, outside, clamp,
               (float *)out->buf, flat_v, weight_v, jac_v);
  Py_END_ALLOW_THREADS
  release(&a);
  Py_RETURN_NONE;
fail:
  release(&a);
  return NULL;
}

PyDoc_STRVAR(block_scatter_doc,
"block_scatter(grad, mark, touched, count, flat, weight, grad_out) -> count\n"
"--\n\n"
"The pool gradient of block_lookup: adds weight[p, k] * grad_out[p, c] at flat (N, 8) int64\n"
"pool indices (-1: skipped) into the accumulator grad (C, S, side, side^2), marking and\n"
"listing vertices as grid_scatter does. Returns the new count.");

static PyObject *py_block_scatter(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"grad", "mark", "touched", "count", "flat", "weight", "grad_out",
                          NULL};
  PyObject *grad_o, *mark_o, *touched_o, *flat_o, *weight_o, *go_o;
  Py_ssize_t count;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOnOOO:block_scatter", names, &grad_o, &mark_o,
                                   &touched_o, &count, &flat_o, &weight_o, &go_o))
    return NULL;
  Args a = {"block_scatter", {{0}}, 0};
  Accumulator acc;
  if (get_accumulator(&a, grad_o, mark_o, touched_o, count, 1, &acc) < 0) goto fail;
  const Py_ssize_t C = acc.C, V = acc.V;
  Py_buffer *flat = get_array(&a, flat_o, "flat", 'i', 8, 2, 0);
  const Py_ssize_t e_shape[2] = {-1, 8};
  if (!flat || check_shape(&a, flat, "flat (N, 8)", e_shape) < 0) goto fail;
  const Py_ssize_t N = flat->shape[0];
  const Py_ssize_t w_shape[2] = {N, 8}, g_shape[2] = {N, C};
  Py_buffer *weight = get_array(&a, weight_o, "weight", 'f', 4, 2, 0);
  if (!weight || check_shape(&a, weight, "weight (N, 8)", w_shape) < 0) goto fail;
  Py_buffer *go = get_array(&a, go_o, "grad_out", 'f', 4, 2, 0);
  if (!go || check_shape(&a, go, "grad_out (N, C)", g_shape) < 0) goto fail;
  const int64_t *fv = (const int64_t *)flat->buf;
  for (Py_ssize_t i = 0; i < N * 8; ++i)
    if (fv[i] >= V) {
      PyErr_Format(PyExc_ValueError, "%s: flat index %lld is outside the %zd vertices", a.fn,
                   (long long)fv[i], V);
      goto fail;
    }
  float *sum = acc.acc;
  uint8_t *mk = acc.mark;
  int32_t *tl = acc.touched;
  const float *wv = (const float *)weight->buf, *gov = (const float *)go->buf;
  Py_BEGIN_ALLOW_THREADS
  for (Py_ssize_t p = 0; p < N; ++p)
    for (int k = 0; k < 8; ++k) {
      const int64_t e = fv[8 * p + k];
      if (e < 0) continue;
      const float w = wv[8 * p + k];
      for (Py_ssize_t c = 0; c < C; ++c) sum[c * V + e] += w * gov[p * C + c];
      touch(mk, tl, &count, V, e);
    }
  Py_END_ALLOW_THREADS
  release(&a);
  return PyLong_FromSsize_t(count);
fail:
  release(&a);
  return NULL;
}

PyDoc_STRVAR(sparse_adam_doc,
"sparse_adam(param, m, v, grad, mark, touched, count, *, lr, beta1, beta2, bias1, bias2,\n"
"            eps, lo=-inf, hi=inf) -> updated\n"
"--\n\n"
"Adam on the entries of param (C, nz, ny, nx) float32 at the first `count` vertices of\n"
"touched whose accumulated gradient grad is non-zero (moments m, v; bias corrections\n"
"bias1 = 1 - beta1^t, bias2 = 1 - beta2^t), each result clipped to [lo, hi]; clears those\n"
"vertices' gradient and marks. Returns the number of entries updated.");

static PyObject *py_sparse_adam(PyObject *self, PyObject *args, PyObject *kw) {
  (void)self;
  static char *names[] = {"param", "m", "v", "grad", "mark", "touched", "count", "lr",
                          "beta1", "beta2", "bias1", "bias2", "eps", "lo", "hi", NULL};
  PyObject *p_o, *m_o, *v_o, *grad_o, *mark_o, *touched_o;
  Py_ssize_t count;
  double lr, b1, b2, c1, c2, eps, lo = -INFINITY, hi = INFINITY;
  if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOOndddddd|dd:sparse_adam", names, &p_o,
                                   &m_o, &v_o, &grad_o, &mark_o, &touched_o, &count, &lr, &b1,
                                   &b2, &c1, &c2, &eps, &lo, &hi))
    return NULL;
  Args a = {"sparse_adam", {{0}}, 0};
  if (!(c1 > 0.0) || !(c2 > 0.0) || !(lo <= hi)) {
    PyErr_Format(PyExc_ValueError, "%s: bias1, bias2 must be > 0 and lo <= hi", a.fn);
    return NULL;
  }
  Py_buffer *param = get_array(&a, p_o, "param", 'f', 4, 4, 1);
  if (!param) goto fail;
  Py_buffer *m = get_array(&a, m_o, "m", 'f', 4, 4, 1);
  if (!m || check_shape(&a, m, "m (param's shape)", param->shape) < 0) goto fail;
  Py_buffer *v = get_array(&a, v_o, "v", 'f', 4, 4, 1);
  if (!v || check_shape(&a, v, "v (param's shape)", param->shape) < 0) goto fail;
  Accumulator acc;
  if (get_accumulator(&a, grad_o, mark_o, touched_o, count, 0, &acc) < 0 ||
      check_shape(&a, acc.grad, "grad (param's shape)", param->shape) < 0)
    goto fail;
  const Py_ssize_t C = acc.C, V = acc.V;
  const int32_t *tl = acc.touched;
  for (Py_ssize_t i = 0; i < count; ++i)
    if (tl[i] < 0 || tl[i] >= V) {
      PyErr_Format(PyExc_ValueError, "%s: touched[%zd] = %d is outside the %zd vertices", a.fn,
                   i, (int)tl[i], V);
      goto fail;
    }
  float *pv = (float *)param->buf, *mv = (float *)m->buf, *vv = (float *)v->buf,
        *gv = acc.acc;
  uint8_t *mk = acc.mark;
  const float flr = (float)lr, fb1 = (float)b1, fb2 = (float)b2, fc1 = (float)c1,
              fc2 = (float)c2, feps = (float)eps, flo = (float)lo, fhi = (float)hi;
  Py_ssize_t updated = 0;
  Py_BEGIN_ALLOW_THREADS
  for (Py_ssize_t i = 0; i < count; ++i) {
    const int64_t u = tl[i];
    mk[u] = 0;
    for (Py_ssize_t c = 0; c < C; ++c) {
      const int64_t e = c * V + u;
      const float g = gv[e];
      if (g == 0.0f) continue;
      gv[e] = 0.0f;
      const float mi = mv[e] * fb1 + g * (1.0f - fb1);
      const float vi = vv[e] * fb2 + (1.0f - fb2) * g * g;
      mv[e] = mi;
      vv[e] = vi;
      float x = pv[e] - flr * (mi / fc1) / (sqrtf(vi / fc2) + feps);
      pv[e] = x < flo ? flo : (x > fhi ? fhi : x);
      ++updated;
    }
  }
  Py_END_ALLOW_THREADS
  release(&a);
  return PyLong_FromSsize_t(updated);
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
    {"block_slots", (PyCFunction)(void (*)(void))py_block_slots, METH_VARARGS | METH_KEYWORDS,
     block_slots_doc},
    {"grid_scatter", (PyCFunction)(void (*)(void))py_grid_scatter,
     METH_VARARGS | METH_KEYWORDS, grid_scatter_doc},
    {"index_scatter", (PyCFunction)(void (*)(void))py_index_scatter,
     METH_VARARGS | METH_KEYWORDS, index_scatter_doc},
    {"block_lookup", (PyCFunction)(void (*)(void))py_block_lookup,
     METH_VARARGS | METH_KEYWORDS, block_lookup_doc},
    {"block_scatter", (PyCFunction)(void (*)(void))py_block_scatter,
     METH_VARARGS | METH_KEYWORDS, block_scatter_doc},
    {"sparse_adam", (PyCFunction)(void (*)(void))py_sparse_adam,
     METH_VARARGS | METH_KEYWORDS, sparse_adam_doc},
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
