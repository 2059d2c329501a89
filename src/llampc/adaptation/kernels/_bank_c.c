/* Compiled bank kernel: one RK4 step of the dynamic bicycle model for all N models of a bank and
 * the weighted squared one-step prediction error of each, in float32.
 *
 * The equations are those of llampc.vehicle.dynamics.dynamic_bicycle (including its low-speed
 * handling: V_SLIP_MIN floor in the slip angles, steering scaled by clip(vx / V_SLIP_MIN, 0, 1),
 * Cr0 tanh(vx / V_ROLL) rolling resistance, Cr2 vx |vx| drag) integrated with classical RK4 in
 * `substeps` equal steps over dt (llampc.vehicle.rk4).  x and y do not enter the dynamics, so the
 * caller passes only (psi, vx, vy, omega) and the observed *increment* x_obs - x_prev (computed in
 * float64); the kernel accumulates the RK4 increment in float32 and compares increments, so float32
 * resolves sub-micrometre errors whatever the position on the track.
 *
 * Vectorisation: the loop over models is written for gcc's auto-vectoriser with glibc's vector
 * math library (libmvec: atan2f, atanf, sinf, tanhf have SIMD variants under -ffast-math).  cos is
 * written as sin(a + pi/2): gcc would otherwise fuse sin(a) and cos(a) into sincos, whose scalar
 * call stops the loop from vectorising.  On x86-64 with gcc the loop is compiled twice
 * (target_clones: x86-64-v3 = AVX2+FMA, and baseline SSE2) and the loader picks one at run time.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define V_SLIP_MIN 0.1f
#define V_ROLL 0.01f
#define HALF_PI_F 1.57079632679489661923f

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) && !defined(BANK_NO_CLONES)
#define BANK_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define BANK_CLONES
#endif

typedef struct {
    float lf, lr, inv_m, inv_iz, cm1, cm2;
    float d, delta, cdel, sdel;
} consts_t;

static inline __attribute__((always_inline)) void
rhs(const consts_t *c, float bf, float br, float cf, float cr, float df, float dr, float cr0, float cr2,
    float psi, float vx, float vy, float om,
    float *dx, float *dy, float *dpsi, float *dvx, float *dvy, float *dom)
{
    float vx_s = fmaxf(vx, V_SLIP_MIN);
    float steer = c->delta * fminf(fmaxf(vx * (1.0f / V_SLIP_MIN), 0.0f), 1.0f);
    float af = steer - atan2f(om * c->lf + vy, vx_s);
    float ar = atan2f(om * c->lr - vy, vx_s);
    float ffy = df * sinf(cf * atanf(bf * af));
    float fry = dr * sinf(cr * atanf(br * ar));
    float frx = (c->cm1 - c->cm2 * vx) * c->d - cr0 * tanhf(vx * (1.0f / V_ROLL)) - cr2 * vx * fabsf(vx);
    float spsi = sinf(psi);
    float cpsi = sinf(psi + HALF_PI_F);  /* not cosf: keeps gcc from emitting scalar sincos */
    *dx = vx * cpsi - vy * spsi;
    *dy = vx * spsi + vy * cpsi;
    *dpsi = om;
    *dvx = (frx - ffy * c->sdel) * c->inv_m + vy * om;
    *dvy = (fry + ffy * c->cdel) * c->inv_m - vx * om;
    *dom = (ffy * c->lf * c->cdel - fry * c->lr) * c->inv_iz;
}

#define CHUNK 1024

/* One RK4 substep for models lo..hi-1 (hi - lo <= CHUNK), accumulating into the increments inc[6][CHUNK]. */
BANK_CLONES
static void bank_substep(const float *restrict th, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi,
                         const consts_t *cst, const float s0[4], float h, float (*restrict inc)[CHUNK])
{
    const consts_t c = *cst;
    const float *restrict Bf = th + lo, *restrict Br = th + n + lo, *restrict Cf = th + 2 * n + lo;
    const float *restrict Cr = th + 3 * n + lo, *restrict Df = th + 4 * n + lo, *restrict Dr = th + 5 * n + lo;
    const float *restrict Cr0 = th + 6 * n + lo, *restrict Cr2 = th + 7 * n + lo;
    float *restrict ix = inc[0], *restrict iy = inc[1], *restrict ip = inc[2];
    float *restrict iu = inc[3], *restrict iv = inc[4], *restrict iw = inc[5];
    const float psi0 = s0[0], vx0 = s0[1], vy0 = s0[2], om0 = s0[3];
    const float h2 = 0.5f * h, h6 = h / 6.0f;
    const Py_ssize_t m = hi - lo;
    for (Py_ssize_t j = 0; j < m; ++j) {
        const float bf = Bf[j], br = Br[j], cf = Cf[j], cr = Cr[j], df = Df[j], dr = Dr[j];
        const float cr0 = Cr0[j], cr2 = Cr2[j];
        const float p = psi0 + ip[j], vx = vx0 + iu[j], vy = vy0 + iv[j], om = om0 + iw[j];
        float k1x, k1y, k1p, k1u, k1v, k1w, k2x, k2y, k2p, k2u, k2v, k2w;
        float k3x, k3y, k3p, k3u, k3v, k3w, k4x, k4y, k4p, k4u, k4v, k4w;
        rhs(&c, bf, br, cf, cr, df, dr, cr0, cr2, p, vx, vy, om, &k1x, &k1y, &k1p, &k1u, &k1v, &k1w);
        rhs(&c, bf, br, cf, cr, df, dr, cr0, cr2, p + h2 * k1p, vx + h2 * k1u, vy + h2 * k1v, om + h2 * k1w,
            &k2x, &k2y, &k2p, &k2u, &k2v, &k2w);
        rhs(&c, bf, br, cf, cr, df, dr, cr0, cr2, p + h2 * k2p, vx + h2 * k2u, vy + h2 * k2v, om + h2 * k2w,
            &k3x, &k3y, &k3p, &k3u, &k3v, &k3w);
        rhs(&c, bf, br, cf, cr, df, dr, cr0, cr2, p + h * k3p, vx + h * k3u, vy + h * k3v, om + h * k3w,
            &k4x, &k4y, &k4p, &k4u, &k4v, &k4w);
        ix[j] += h6 * (k1x + 2.f * k2x + 2.f * k3x + k4x);
        iy[j] += h6 * (k1y + 2.f * k2y + 2.f * k3y + k4y);
        ip[j] += h6 * (k1p + 2.f * k2p + 2.f * k3p + k4p);
        iu[j] += h6 * (k1u + 2.f * k2u + 2.f * k3u + k4u);
        iv[j] += h6 * (k1v + 2.f * k2v + 2.f * k3v + k4v);
        iw[j] += h6 * (k1w + 2.f * k2w + 2.f * k3w + k4w);
    }
}

/* Weighted squared error of the increments against the observed increment. */
BANK_CLONES
static void bank_error(Py_ssize_t m, float (*restrict inc)[CHUNK], const float o[6], const float w[6],
                       float *restrict out)
{
    for (Py_ssize_t j = 0; j < m; ++j) {
        float e0 = inc[0][j] - o[0], e1 = inc[1][j] - o[1], e2 = inc[2][j] - o[2];
        float e3 = inc[3][j] - o[3], e4 = inc[4][j] - o[4], e5 = inc[5][j] - o[5];
        out[j] = w[0] * e0 * e0 + w[1] * e1 * e1 + w[2] * e2 * e2 + w[3] * e3 * e3 + w[4] * e4 * e4
                 + w[5] * e5 * e5;
    }
}

static void bank_chunk(const float *th, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi, const consts_t *c,
                       const float s0[4], const float ob[6], const float wf[6], float h, int substeps, float *out)
{
    float inc[6][CHUNK];
    const Py_ssize_t m = hi - lo;
    for (int i = 0; i < 6; ++i)
        for (Py_ssize_t j = 0; j < m; ++j) inc[i][j] = 0.0f;
    for (int s = 0; s < substeps; ++s) bank_substep(th, n, lo, hi, c, s0, h, inc);
    bank_error(m, inc, ob, wf, out + lo);
}


static PyObject *
step_dynamic(PyObject *self, PyObject *args)
{
    Py_buffer theta = {0}, out = {0};
    Py_ssize_t n;
    double cs[6], st[4], u[2], dobs[6], w[6], dt;
    int substeps, nthreads;
    if (!PyArg_ParseTuple(args, "y*n(dddddd)(dddd)(dd)(dddddd)(dddddd)diiw*", &theta, &n,
                          &cs[0], &cs[1], &cs[2], &cs[3], &cs[4], &cs[5], &st[0], &st[1], &st[2], &st[3],
                          &u[0], &u[1], &dobs[0], &dobs[1], &dobs[2], &dobs[3], &dobs[4], &dobs[5],
                          &w[0], &w[1], &w[2], &w[3], &w[4], &w[5], &dt, &substeps, &nthreads, &out))
        return NULL;
    PyObject *ret = NULL;
    if (n < 0 || theta.len != (Py_ssize_t)(8 * n * sizeof(float)) || out.len != (Py_ssize_t)(n * sizeof(float))) {
        PyErr_SetString(PyExc_ValueError, "step_dynamic: theta must hold 8*n float32, out n float32");
        goto done;
    }
    if (substeps < 1) {
        PyErr_SetString(PyExc_ValueError, "step_dynamic: substeps must be >= 1");
        goto done;
    }
    {
        consts_t c;
        c.lf = (float)cs[0]; c.lr = (float)cs[1]; c.inv_m = (float)(1.0 / cs[2]); c.inv_iz = (float)(1.0 / cs[3]);
        c.cm1 = (float)cs[4]; c.cm2 = (float)cs[5];
        c.d = (float)u[0]; c.delta = (float)u[1];
        c.cdel = (float)cos(u[1]); c.sdel = (float)sin(u[1]);
        /* psi only enters through sin/cos: wrap it so float32 keeps its resolution */
        float s0[4] = {(float)remainder(st[0], 6.283185307179586476925), (float)st[1], (float)st[2], (float)st[3]};
        float ob[6], wf[6];
        for (int i = 0; i < 6; ++i) { ob[i] = (float)dobs[i]; wf[i] = (float)w[i]; }
        float h = (float)(dt / substeps);
        const float *th = (const float *)theta.buf;
        float *o = (float *)out.buf;
        Py_ssize_t nchunks = (n + CHUNK - 1) / CHUNK;
        int nt = nthreads < 1 ? 1 : nthreads;
        if (nchunks < 2) nt = 1;
        Py_BEGIN_ALLOW_THREADS
#ifdef _OPENMP
#pragma omp parallel for num_threads(nt) schedule(dynamic, 1) if (nt > 1)
#endif
        for (Py_ssize_t k = 0; k < nchunks; ++k) {
            Py_ssize_t lo = k * CHUNK, hi = lo + CHUNK < n ? lo + CHUNK : n;
            bank_chunk(th, n, lo, hi, &c, s0, ob, wf, h, substeps, o);
        }
        Py_END_ALLOW_THREADS
        (void)nt;
    }
    Py_INCREF(Py_None);
    ret = Py_None;
done:
    PyBuffer_Release(&theta);
    PyBuffer_Release(&out);
    return ret;
}

static PyObject *
build_info(PyObject *self, PyObject *noargs)
{
#ifdef _OPENMP
    int omp = 1;
#else
    int omp = 0;
#endif
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) && !defined(BANK_NO_CLONES)
    int clones = 1;
#else
    int clones = 0;
#endif
#ifdef __FAST_MATH__
    int fm = 1;
#else
    int fm = 0;
#endif
    return Py_BuildValue("{s:i,s:i,s:i}", "openmp", omp, "target_clones", clones, "fast_math", fm);
}

static PyMethodDef methods[] = {
    {"step_dynamic", step_dynamic, METH_VARARGS,
     "step_dynamic(theta_soa, n, consts6, (psi, vx, vy, omega), (d, delta), dobs6, weights6, dt, substeps, "
     "nthreads, out) -> None: weighted squared one-step errors of n dynamic-bicycle models (float32)."},
    {"build_info", build_info, METH_NOARGS, "How the module was compiled (OpenMP, target clones, fast math)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_bank_c", "Compiled model-bank kernel (float32).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__bank_c(void) { return PyModule_Create(&moddef); }
