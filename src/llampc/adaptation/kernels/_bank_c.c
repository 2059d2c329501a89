/* Compiled bank kernel: one RK4 step of the dynamic bicycle model for all N models of a bank and
 * the weighted squared one-step prediction error of each, in float32, plus the look-back window's
 * bookkeeping (running sums, non-finite counts, argmin, top-K) in the same pass.
 *
 * The equations are those of llampc.vehicle.dynamics.dynamic_bicycle (including its low-speed
 * handling: V_SLIP_MIN floor in the slip angles, steering scaled by clip(vx / V_SLIP_MIN, 0, 1),
 * Cr0 tanh(vx / V_ROLL) rolling resistance, Cr2 vx |vx| drag) integrated with classical RK4 in
 * `substeps` equal steps over dt (llampc.vehicle.rk4).  x and y do not enter the dynamics, so the
 * caller passes only (psi, vx, vy, omega) and the observed *increment* x_obs - x_prev (computed in
 * float64); the kernel accumulates the RK4 increment in float32 and compares increments, so float32
 * resolves sub-micrometre errors whatever the position on the track.
 *
 * Vectorisation: the loops over models are written for gcc's auto-vectoriser.  atan and sin are inline
 * float32 polynomials (fast_atan, fast_atan_ratio, fast_sin, small_sincos below: no library call, so
 * every loop vectorises); the one libm function left in a loop is tanhf, on the low-speed path only
 * (some |vx| < 0.1 in a chunk; glibc's libmvec gives it SIMD variants under -ffast-math).  On x86-64
 * with gcc the hot loops are compiled three times (target_clones: x86-64-v4 = AVX-512, x86-64-v3 =
 * AVX2+FMA, baseline SSE2) and the loader picks one at run time; the float32 results, and with them
 * the model the look-back selects, are those of the clone this CPU runs.  OpenMP splits the models
 * into chunks of CHUNK.  Figures: benchmarks/README.md.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <stdint.h>
#include <float.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define RECENT_MAX 64  /* most ring rows of the fused recent top-K (the look-back's short window) */
#define V_SLIP_MIN 0.1f
#define V_ROLL 0.01f
#define HALF_PI_F 1.57079632679489661923f

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) && !defined(BANK_NO_CLONES)
#if __GNUC__ >= 11 /* the x86-64-vN names */
#define BANK_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define BANK_CLONES __attribute__((target_clones("avx2", "default")))
#endif
#else
#define BANK_CLONES
#endif

typedef struct {
    float lf, lr, inv_m, inv_iz, cm1, cm2;
    float d, delta, cdel, sdel;
} consts_t;

/* Inline float32 approximations (no library calls: the loop vectorises on every clone).  The
 * coefficients come from benchmarks/fit_kernel_poly.py (minimax on a dense grid, float32 Horner with
 * fma); max errors against numpy float64 measured by tests/adaptation/test_kernel_math.py through the
 * test entry point `approx` below:
 *   atan: relative 1.5e-7 on [0, 1] (script), 1.5e-7 relative incl. the |x| > 1 reduction
 *         pi/2 - atan(1/x) (test, |x| up to 1e30; +-inf -> +-pi/2, NaN -> NaN);
 *   sin:  absolute 1.4e-7 on [0, pi/2] (script, odd), 1.8e-7 absolute for |x| <= 8 after the
 *         reduction to [-pi, pi] (round(x / 2 pi)) and the reflection x -> +-pi - x (test; the
 *         kernel's arguments: psi wrapped to [-pi, pi] + pi/2, C atan(.) with C < 5); beyond, the
 *         float32 2 pi (fast math merges its two-part split) adds ~2.7e-8 per period; +-inf, NaN ->
 *         non-finite. */
#define ATAN_C1 -0.33333072f
#define ATAN_C2 0.19992621f
#define ATAN_C3 -0.14203656f
#define ATAN_C4 0.1064098f
#define ATAN_C5 -0.07504399f
#define ATAN_C6 0.042692836f
#define ATAN_C7 -0.016069485f
#define ATAN_C8 0.0028501146f
#define SIN_C1 -0.16666667f
#define SIN_C2 0.008333329f
#define SIN_C3 -0.00019840703f
#define SIN_C4 2.7518863e-06f
#define SIN_C5 -2.3794826e-08f
#define PI_HI 3.140625f                        /* 8 significant bits: k * PI_HI exact */
#define PI_LO 9.67653589793e-4f                /* pi - PI_HI */
#define INV_TWO_PI 0.159154943091895335769f
/* sin/cos of a small angle d (|d| <= D_MAX) by Taylor polynomials, for the heading of RK4 stages 2-4 by
 * angle addition from the substep's start heading (see bank_substep_impl): truncation errors
 * |d|^9 / 9! <= 5.4e-9 (sin) and |d|^10 / 10! <= 2.7e-10 (cos) at |d| = 0.5 */
#define D_MAX 0.5f
#define SD_C1 -0.16666667f
#define SD_C2 0.008333333f
#define SD_C3 -0.0001984127f
#define CD_C1 -0.5f
#define CD_C2 0.041666668f
#define CD_C3 -0.0013888889f
#define CD_C4 2.4801588e-05f

/* atan(z) for z in [0, 1] by the polynomial, pi/2 - that where big (z is the reciprocal of the argument's
 * magnitude), with the sign of s. */
static inline __attribute__((always_inline)) float atan_reduced(float z, int big, float s)
{
    float t = z * z;
    float p = ATAN_C8;
    p = p * t + ATAN_C7; p = p * t + ATAN_C6; p = p * t + ATAN_C5; p = p * t + ATAN_C4;
    p = p * t + ATAN_C3; p = p * t + ATAN_C2; p = p * t + ATAN_C1;
    p = z + z * t * p;
    float r = big ? HALF_PI_F - p : p;
    return copysignf(r, s);
}

static inline __attribute__((always_inline)) float fast_atan(float x)
{
    float a = fabsf(x);
    int big = a > 1.0f;
    return atan_reduced(big ? 1.0f / a : a, big, x);  /* inf -> 0 (atan = pi/2); NaN stays NaN */
}

/* atan(y / x) for x > 0 (the slip angles, x = max(vx, V_SLIP_MIN)) with one division: the atan2-style
 * reduction z = min(|y|, x) / max(|y|, x) in [0, 1], then pi/2 - atan(z) where |y| > x, and the sign of
 * y (the same polynomial as fast_atan; z is one rounding of the exact ratio instead of the two of
 * (y * (1 / x)) and 1 / t).  y = +-inf -> +-pi/2. */
static inline __attribute__((always_inline)) float fast_atan_ratio(float y, float x)
{
    float a = fabsf(y);
    int big = a > x;
    return atan_reduced((big ? x : a) / (big ? a : x), big, y);
}

static inline __attribute__((always_inline)) float fast_sin(float x)
{
    /* k = round(x / 2 pi) through an int conversion (vectorises on SSE2 too); |x| >= 2^31 pi or
     * non-finite x gives a garbage k but then r stays huge / non-finite, so does the result */
    float q = x * INV_TWO_PI;
    float k = (float)(int)(q + copysignf(0.5f, q));
    float r = (x - k * (2.0f * PI_HI)) - k * (2.0f * PI_LO);  /* [-pi, pi] */
    float a = fabsf(r);
    float ra = a > HALF_PI_F ? (PI_HI - a) + PI_LO : a;       /* sin(pi - a) = sin(a), [0, pi/2] */
    float t = ra * ra;
    float p = SIN_C5;
    p = p * t + SIN_C4; p = p * t + SIN_C3; p = p * t + SIN_C2; p = p * t + SIN_C1;
    p = ra + ra * t * p;
    return copysignf(p, r);
}

static inline __attribute__((always_inline)) void small_sincos(float d, float *sd, float *cd)
{
    float t = d * d;
    float ps = SD_C3;
    ps = ps * t + SD_C2; ps = ps * t + SD_C1;
    *sd = d + d * t * ps;
    float pc = CD_C4;
    pc = pc * t + CD_C3; pc = pc * t + CD_C2; pc = pc * t + CD_C1;
    *cd = 1.0f + t * pc;
}

/* The part of the right-hand side that does not depend on the model's parameters: slip angles,
 * sin/cos psi, rolling-resistance sign.  exact_tanh = 0: tanh(vx / V_ROLL) replaced by sign(vx), exact
 * in float32 for |vx| >= 0.1 (tanh(t) rounds to +-1 for |t| >= 9.1); *slow is set where |vx| < 0.1 and
 * the caller then recomputes with exact_tanh = 1 (tanhf, clamped at +-10). */
typedef struct { float af, ar, tt, spsi, cpsi; } shared_t;

static inline __attribute__((always_inline)) void
rhs_shared(const consts_t *c, float psi, float vx, float vy, float om, const int with_xy, const int exact_tanh,
           shared_t *sh, int *slow)
{
    float vx_s = fmaxf(vx, V_SLIP_MIN);  /* > 0: atan2(y, vx_s) = atan(y / vx_s) */
    float steer = c->delta * fminf(fmaxf(vx * (1.0f / V_SLIP_MIN), 0.0f), 1.0f);
    sh->af = steer - fast_atan_ratio(om * c->lf + vy, vx_s);
    sh->ar = fast_atan_ratio(om * c->lr - vy, vx_s);
    if (exact_tanh) {
        sh->tt = tanhf(fminf(fmaxf(vx * (1.0f / V_ROLL), -10.0f), 10.0f));
    } else {
        sh->tt = copysignf(1.0f, vx);
        *slow |= fabsf(vx) < V_SLIP_MIN;
    }
    if (with_xy) {  /* compile-time constant after inlining */
        sh->spsi = fast_sin(psi);
        sh->cpsi = fast_sin(psi + HALF_PI_F);
    } else {
        sh->spsi = 0.0f;
        sh->cpsi = 0.0f;
    }
}

/* The model-dependent part: tire and drive forces and the velocity derivatives (in two halves: the
 * Pacejka atan arguments, then the forces; the kernel runs them as separate passes). */
static inline __attribute__((always_inline)) void
pacejka_args(float bf, float br, float cf, float cr, const shared_t *sh, float *gf, float *gr)
{
    *gf = cf * fast_atan(bf * sh->af);
    *gr = cr * fast_atan(br * sh->ar);
}

static inline __attribute__((always_inline)) void
forces(const consts_t *c, float gf, float gr, float df, float dr, float cr0, float cr2, float tt,
       float vx, float vy, float om, float *dvx, float *dvy, float *dom)
{
    float ffy = df * fast_sin(gf);
    float fry = dr * fast_sin(gr);
    float frx = (c->cm1 - c->cm2 * vx) * c->d - cr0 * tt - cr2 * vx * fabsf(vx);
    *dvx = (frx - ffy * c->sdel) * c->inv_m + vy * om;
    *dvy = (fry + ffy * c->cdel) * c->inv_m - vx * om;
    *dom = (ffy * c->lf * c->cdel - fry * c->lr) * c->inv_iz;
}

#define CHUNK 1024

/* One RK4 substep for models lo..hi-1 (hi - lo <= CHUNK), accumulating into the increments inc[6][CHUNK].
 *
 * Written as short passes over blocks of BLK models (stage by stage; per stage one pass for the
 * model-independent part, one for the tire forces) instead of one loop doing all four stages: the
 * four stages form one long dependency chain (divisions, polynomials), and a loop body of ~1000
 * vector instructions per model vector is latency-bound (the out-of-order window cannot reach the
 * next, independent, iteration); short passes keep many independent iterations in flight.  The
 * operations and their order per model are those of one fused RK4 step.
 *
 * first = 1 (first substep: inc is 0, every model starts from s0): the shared part of the first stage
 * comes precomputed in *sh0.  sin/cos psi of the stages: psi = bp + d with bp the substep's start heading
 * (sin/cos bp shared by all models in the first substep, two fast_sin per model in later ones) and
 * d = c h omega, by angle addition with small_sincos(d) (6 fast_sin per model and substep fewer); where
 * some |d| of a block exceeds D_MAX at a stage (|omega| > 25 rad/s at h = 0.02), that block's stage
 * takes sin/cos of psi directly.  Returns whether some stage speed had |vx| < 0.1 (only tracked when
 * exact_tanh = 0; the caller then recomputes the chunk with exact_tanh = 1).  Speed-ups of the block
 * passes and the angle addition: benchmarks/README.md.  One function of ~100 lines on purpose: the passes
 * share the block buffers on the stack and are specialised together by the constant flags, and the
 * compiled float32 arithmetic (which the look-back's argmin sees) stays as it is. */
#ifndef BLK
#define BLK 128
#endif

static inline __attribute__((always_inline)) int
bank_substep_impl(const float *restrict th, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi,
                  const consts_t *cst, const float s0[4], const shared_t *sh0, float h,
                  float (*restrict inc)[CHUNK], const int with_xy, const int first, const int exact_tanh)
{
    const consts_t c = *cst;
    const shared_t s1 = *sh0;
    const float psi0 = s0[0], vx0 = s0[1], vy0 = s0[2], om0 = s0[3];
    const float k1x0 = vx0 * s1.cpsi - vy0 * s1.spsi, k1y0 = vx0 * s1.spsi + vy0 * s1.cpsi;
    const float h2 = 0.5f * h, h6 = h / 6.0f;
    const float cnext[4] = {h2, h2, h, 0.0f}, wst[4] = {1.0f, 2.0f, 2.0f, 1.0f};
    int slow = 0;
    float bp[BLK], bu[BLK], bv[BLK], bw[BLK];          /* the substep's start state */
    float sp[BLK], su[BLK], sv[BLK], sw[BLK];          /* the current stage's state */
    float ax[BLK], ay[BLK], ap[BLK], au[BLK], av[BLK], aw[BLK];  /* k1 + 2 k2 + 2 k3 + k4 */
    float AF[BLK], AR[BLK], TT[BLK], GF[BLK], GR[BLK];
    float sb[BLK], cb[BLK], dd[BLK];  /* sin/cos of the start heading bp, the stage's heading step d */
    for (Py_ssize_t b0 = lo; b0 < hi; b0 += BLK) {
        const Py_ssize_t m = hi - b0 < BLK ? hi - b0 : BLK, o = b0 - lo;
        const float *restrict Bf = th + b0, *restrict Br = th + n + b0, *restrict Cf = th + 2 * n + b0;
        const float *restrict Cr = th + 3 * n + b0, *restrict Df = th + 4 * n + b0;
        const float *restrict Dr = th + 5 * n + b0, *restrict Cr0 = th + 6 * n + b0, *restrict Cr2 = th + 7 * n + b0;
        float *restrict ix = inc[0] + o, *restrict iy = inc[1] + o, *restrict ip = inc[2] + o;
        float *restrict iu = inc[3] + o, *restrict iv = inc[4] + o, *restrict iw = inc[5] + o;
        for (Py_ssize_t j = 0; j < m; ++j) {
            if (first) { bp[j] = psi0; bu[j] = vx0; bv[j] = vy0; bw[j] = om0; }
            else { bp[j] = psi0 + ip[j]; bu[j] = vx0 + iu[j]; bv[j] = vy0 + iv[j]; bw[j] = om0 + iw[j]; }
            sp[j] = bp[j]; su[j] = bu[j]; sv[j] = bv[j]; sw[j] = bw[j];
        }
        if (with_xy) {  /* the stages' sin/cos psi = sin/cos(bp + d) by angle addition */
            if (first)
                for (Py_ssize_t j = 0; j < m; ++j) { sb[j] = s1.spsi; cb[j] = s1.cpsi; }
            else
                for (Py_ssize_t j = 0; j < m; ++j) { sb[j] = fast_sin(bp[j]); cb[j] = fast_sin(bp[j] + HALF_PI_F); }
            for (Py_ssize_t j = 0; j < m; ++j) dd[j] = 0.0f;  /* stage 1: d = 0, sin/cos psi = sb, cb exactly */
        }
        int far = 0;  /* some |d| > D_MAX in this block at this stage: sin/cos psi directly */
        for (int st = 0; st < 4; ++st) {
            const float cn = cnext[st], ws = wst[st];
            const int pre = first && st == 0;  /* the shared part is s1 */
            if (!pre && with_xy && !far) {
                for (Py_ssize_t j = 0; j < m; ++j) {  /* pass 1, as below with sin/cos psi by angle addition */
                    shared_t sh;
                    rhs_shared(&c, sp[j], su[j], sv[j], sw[j], 0, exact_tanh, &sh, &slow);
                    float sd, cd;
                    small_sincos(dd[j], &sd, &cd);
                    sh.spsi = sb[j] * cd + cb[j] * sd;
                    sh.cpsi = cb[j] * cd - sb[j] * sd;
                    AF[j] = sh.af; AR[j] = sh.ar; TT[j] = sh.tt;
                    const float dx = su[j] * sh.cpsi - sv[j] * sh.spsi, dy = su[j] * sh.spsi + sv[j] * sh.cpsi;
                    if (st == 0) { ax[j] = dx; ay[j] = dy; ap[j] = sw[j]; }
                    else { ax[j] += ws * dx; ay[j] += ws * dy; ap[j] += ws * sw[j]; }
                }
            } else if (!pre) {
                for (Py_ssize_t j = 0; j < m; ++j) {  /* pass 1: slip angles, rolling sign, sin/cos psi */
                    shared_t sh;
                    rhs_shared(&c, sp[j], su[j], sv[j], sw[j], with_xy, exact_tanh, &sh, &slow);
                    AF[j] = sh.af; AR[j] = sh.ar; TT[j] = sh.tt;
                    const float dx = su[j] * sh.cpsi - sv[j] * sh.spsi, dy = su[j] * sh.spsi + sv[j] * sh.cpsi;
                    if (st == 0) {
                        if (with_xy) { ax[j] = dx; ay[j] = dy; }
                        ap[j] = sw[j];
                    } else {
                        if (with_xy) { ax[j] += ws * dx; ay[j] += ws * dy; }
                        ap[j] += ws * sw[j];
                    }
                }
            } else {
                for (Py_ssize_t j = 0; j < m; ++j) {
                    if (with_xy) { ax[j] = k1x0; ay[j] = k1y0; }
                    ap[j] = om0;
                }
            }
            for (Py_ssize_t j = 0; j < m; ++j) {  /* pass 2: the Pacejka atan */
                shared_t sh;
                if (pre) sh = s1;
                else { sh.af = AF[j]; sh.ar = AR[j]; }
                pacejka_args(Bf[j], Br[j], Cf[j], Cr[j], &sh, &GF[j], &GR[j]);
            }
            float dmax = 0.0f;
            for (Py_ssize_t j = 0; j < m; ++j) {  /* pass 3: tire forces, velocity derivatives, next stage */
                float du, dv, dw;
                forces(&c, GF[j], GR[j], Df[j], Dr[j], Cr0[j], Cr2[j], pre ? s1.tt : TT[j], su[j], sv[j], sw[j],
                       &du, &dv, &dw);
                if (st == 0) { au[j] = du; av[j] = dv; aw[j] = dw; }
                else { au[j] += ws * du; av[j] += ws * dv; aw[j] += ws * dw; }
                dd[j] = cn * sw[j];  /* (cn = 0 after the last stage) */
                if (st < 3) {
                    sp[j] = bp[j] + dd[j];
                    su[j] = bu[j] + cn * du; sv[j] = bv[j] + cn * dv; sw[j] = bw[j] + cn * dw;
                }
            }
            if (with_xy && st < 3)  /* (a separate loop: the max reduction vectorises there) */
                for (Py_ssize_t j = 0; j < m; ++j) dmax = fmaxf(dmax, fabsf(dd[j]));
            far = !(dmax <= D_MAX);  /* NaN or inf d: sin/cos directly (non-finite stays non-finite) */
        }
        for (Py_ssize_t j = 0; j < m; ++j) {
            if (with_xy) { ix[j] += h6 * ax[j]; iy[j] += h6 * ay[j]; }
            ip[j] += h6 * ap[j]; iu[j] += h6 * au[j]; iv[j] += h6 * av[j]; iw[j] += h6 * aw[j];
        }
    }
    return slow;
}

typedef int (*substep_fn)(const float *restrict, Py_ssize_t, Py_ssize_t, Py_ssize_t, const consts_t *,
                          const float *, const shared_t *, float, float (*restrict)[CHUNK]);

#define DEF_SUBSTEP(NAME, XY, FIRST, EXACT)                                                                   \
    BANK_CLONES static int NAME(const float *restrict th, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi,          \
                                const consts_t *cst, const float *s0, const shared_t *sh0, float h,            \
                                float (*restrict inc)[CHUNK])                                                  \
    {                                                                                                          \
        return bank_substep_impl(th, n, lo, hi, cst, s0, sh0, h, inc, XY, FIRST, EXACT);                     \
    }
/* [with_xy][first][exact_tanh]; without x and y their weights are 0: increments stay 0, not compared */
DEF_SUBSTEP(sub_000, 0, 0, 0) DEF_SUBSTEP(sub_001, 0, 0, 1) DEF_SUBSTEP(sub_010, 0, 1, 0)
DEF_SUBSTEP(sub_011, 0, 1, 1) DEF_SUBSTEP(sub_100, 1, 0, 0) DEF_SUBSTEP(sub_101, 1, 0, 1)
DEF_SUBSTEP(sub_110, 1, 1, 0) DEF_SUBSTEP(sub_111, 1, 1, 1)
static const substep_fn SUBSTEPS[2][2][2] = {{{sub_000, sub_001}, {sub_010, sub_011}},
                                             {{sub_100, sub_101}, {sub_110, sub_111}}};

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

/* The end of chunk c (models c * CHUNK .. chunk_hi - 1) of n models. */
static inline Py_ssize_t chunk_hi(Py_ssize_t c, Py_ssize_t n)
{
    return c * CHUNK + CHUNK < n ? c * CHUNK + CHUNK : n;
}

/* Threads for a pass over nchunks chunks with `requested` threads (at least 1; 1 without OpenMP). */
static int pass_threads(Py_ssize_t nchunks, int requested)
{
#ifdef _OPENMP
    int nt = nchunks < requested ? (int)nchunks : requested;
    return nt < 1 ? 1 : nt;
#else
    (void)nchunks; (void)requested;
    return 1;
#endif
}

/* One chunk of a pass: chunk c on thread t (0 <= t < the pass's thread count). */
typedef void (*chunk_fn)(void *ctx, Py_ssize_t c, int t);

/* The chunk loop of every pass: chunks 0..nchunks-1 split statically over nt threads (nt = 1: all on the
 * caller's thread), each thread's chunks in increasing order.  Called without the GIL. */
static void for_each_chunk(Py_ssize_t nchunks, int nt, chunk_fn fn, void *ctx)
{
#ifdef _OPENMP
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        const int t = omp_get_thread_num();
#pragma omp for schedule(static)
        for (Py_ssize_t c = 0; c < nchunks; ++c) fn(ctx, c, t);
    }
#else
    (void)nt;
    for (Py_ssize_t c = 0; c < nchunks; ++c) fn(ctx, c, 0);
#endif
}

/* What window_chunk returns for one chunk: the smallest window sum over its models with bad == 0, and how
 * many of its new errors were non-finite. */
typedef struct { double best; Py_ssize_t nbad; } chunk_res_t;

/* The sum update (window_chunk_update) is compiled without fast math: the operations, their order and
 * their rounding are those of the numpy code it replaces (sum - old, then + new), and the inf/NaN tests
 * are real. */
#if defined(__GNUC__) && !defined(__clang__)
#define NO_FAST_MATH __attribute__((optimize("no-fast-math")))
#else
#define NO_FAST_MATH
#endif

/* Finiteness on the bits (the compiler may not drop the test, whatever the math flags). */
static inline uint32_t f32_bits(float v) { uint32_t b; memcpy(&b, &v, sizeof b); return b; }
#define F32_FINITE(b) (((b) & 0x7f800000u) != 0x7f800000u)

/* Branch-free so that it vectorises (the selects become blends); the arithmetic is still that of
 * the numpy code: sum - old (finite old only), then + new (finite new only); x - 0.0 and x + 0.0 are
 * exact, so the results equal the branchy version bit for bit (a sum is never -0.0). */
BANK_CLONES NO_FAST_MATH static void
window_chunk_update(Py_ssize_t m, const float *restrict e, float *restrict r, double *restrict sm,
                    int *restrict bd, int subtract_old, Py_ssize_t *nbad_out)
{
    int nbad = 0;
    const uint32_t keep_old = subtract_old ? 0xffffffffu : 0u;
    for (Py_ssize_t j = 0; j < m; ++j) {
        const uint32_t ob = f32_bits(r[j]), vb = f32_bits(e[j]);
        const uint32_t ofin = -(uint32_t)F32_FINITE(ob), vfin = -(uint32_t)F32_FINITE(vb);  /* all ones or 0 */
        const uint32_t sub = ofin & keep_old;
        float so, sv, rv;
        const uint32_t sob = ob & sub, svb = vb & vfin, rvb = (vb & vfin) | (0x7f800000u & ~vfin);
        memcpy(&so, &sob, sizeof so); memcpy(&sv, &svb, sizeof sv); memcpy(&rv, &rvb, sizeof rv);
        sm[j] = (sm[j] - (double)so) + (double)sv;   /* so, sv: the value or +0.0 */
        const int nb = (int)(~vfin & 1u);
        bd[j] += nb - (int)(keep_old & ~ofin & 1u);
        r[j] = rv;                                   /* non-finite -> +inf */
        nbad += nb;
    }
    *nbad_out = nbad;
}

/* min of sum over the models with bad == 0 (DBL_MAX when none: window sums are far below it).  Fast math
 * is harmless here (a min does not round, all values are finite) and lets the reduction vectorise. */
BANK_CLONES static double
window_chunk_min(Py_ssize_t m, const double *restrict sm, const int *restrict bd)
{
    double best = DBL_MAX;
    for (Py_ssize_t j = 0; j < m; ++j) {
        const double k = bd[j] == 0 ? sm[j] : DBL_MAX;
        best = k < best ? k : best;
    }
    return best;
}

/* Look-back window bookkeeping of one chunk, fused with the kernel (LookBack.update, see lookback.py):
 * the leaving row's finite values are subtracted from the float64 running sum (non-finite ones decrement
 * the per-model count `bad`), the new errors are stored in the ring row (non-finite -> +inf, counted in
 * `bad`, kept out of the sum), and the chunk's smallest sum over models with bad == 0 is returned (the
 * index, lowest on ties, is looked up at the end, in the winning chunk only: window_argmin). */
static void
window_chunk(Py_ssize_t lo, Py_ssize_t m, const float *restrict e, float *restrict row, double *restrict sum,
             int *restrict bad, int subtract_old, chunk_res_t *res)
{
    window_chunk_update(m, e, row + lo, sum + lo, bad + lo, subtract_old, &res->nbad);
    res->best = window_chunk_min(m, sum + lo, bad + lo);
}

/* The argmin over the chunks' results: the first chunk with the smallest minimum, then the first model of
 * it that has it (so ties keep the lowest index); -1 when every model is excluded. */
static Py_ssize_t window_argmin(const chunk_res_t *res, Py_ssize_t nchunks, Py_ssize_t n, const double *sum,
                                const int *bad)
{
    double best = DBL_MAX;
    Py_ssize_t cb = -1;
    for (Py_ssize_t c = 0; c < nchunks; ++c)
        if (res[c].best < best) { best = res[c].best; cb = c; }
    if (cb < 0) return -1;
    for (Py_ssize_t j = cb * CHUNK; j < chunk_hi(cb, n); ++j)
        if (bad[j] == 0 && sum[j] == best) return j;
    return -1;  /* not reached */
}

/* One call's inputs as the kernel uses them (make_job). */
typedef struct {
    consts_t c;
    float s0[4], ob[6], wf[6], h;
    shared_t sh0;  /* the shared part of the first RK4 stage (same start state for every model) */
    int substeps, nthreads, with_xy, force_exact;
} job_t;

/* The observed increment and the weights in float32 (make_job, window_pred_dynamic). */
static void set_obs(job_t *jb, const double dobs[6], const double w[6])
{
    for (int i = 0; i < 6; ++i) { jb->ob[i] = (float)dobs[i]; jb->wf[i] = (float)w[i]; }
}

static int make_job(job_t *jb, const double cs[6], const double st[4], const double u[2], const double dobs[6],
                    const double w[6], double dt, int substeps, int nthreads)
{
    if (substeps < 1) {
        PyErr_SetString(PyExc_ValueError, "bank kernel: substeps must be >= 1");
        return -1;
    }
    consts_t *c = &jb->c;
    c->lf = (float)cs[0]; c->lr = (float)cs[1]; c->inv_m = (float)(1.0 / cs[2]); c->inv_iz = (float)(1.0 / cs[3]);
    c->cm1 = (float)cs[4]; c->cm2 = (float)cs[5];
    c->d = (float)u[0]; c->delta = (float)u[1];
    c->cdel = (float)cos(u[1]); c->sdel = (float)sin(u[1]);
    /* psi only enters through sin/cos: wrap it so float32 keeps its resolution */
    jb->s0[0] = (float)remainder(st[0], 6.283185307179586476925);
    jb->s0[1] = (float)st[1]; jb->s0[2] = (float)st[2]; jb->s0[3] = (float)st[3];
    set_obs(jb, dobs, w);
    jb->h = (float)(dt / substeps);
    jb->substeps = substeps;
    jb->nthreads = nthreads < 1 ? 1 : nthreads;
    /* x, y never feed back into the dynamics: with both weights 0 their integration is skipped exactly */
    jb->with_xy = (w[0] != 0.0 || w[1] != 0.0);
    jb->force_exact = 0;
    {   /* once per call, in double with libm (scalar): the first stage's model-independent terms */
        double psi = remainder(st[0], 6.283185307179586476925), vx = (float)st[1], vy = (float)st[2];
        double om = (float)st[3];
        double vx_s = vx > V_SLIP_MIN ? vx : (double)V_SLIP_MIN;
        double sc = vx / (double)V_SLIP_MIN;
        sc = sc < 0.0 ? 0.0 : (sc > 1.0 ? 1.0 : sc);
        double tv = vx / (double)V_ROLL;
        tv = tv < -10.0 ? -10.0 : (tv > 10.0 ? 10.0 : tv);
        jb->sh0.af = (float)((double)c->delta * sc - atan((om * (double)c->lf + vy) / vx_s));
        jb->sh0.ar = (float)atan((om * (double)c->lr - vy) / vx_s);
        jb->sh0.tt = (float)tanh(tv);
        jb->sh0.spsi = jb->with_xy ? (float)sin(psi) : 0.0f;
        jb->sh0.cpsi = jb->with_xy ? (float)cos(psi) : 0.0f;
    }
    return 0;
}

/* The RK4 increments inc[6][0..hi-lo) of the models lo..hi-1 (hi - lo <= CHUNK): the prediction half of
 * bank_chunk (predict_dynamic stores them, window_pred_dynamic compares them later). */
static void bank_increments(const float *th, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi, const job_t *jb,
                            float (*inc)[CHUNK])
{
    const Py_ssize_t m = hi - lo;
    for (int exact = jb->force_exact ? 1 : 0; exact < 2; ++exact) {
        for (int i = 0; i < 6; ++i)
            for (Py_ssize_t j = 0; j < m; ++j) inc[i][j] = 0.0f;
        int slow = 0;
        for (int s = 0; s < jb->substeps; ++s)
            slow |= SUBSTEPS[jb->with_xy ? 1 : 0][s == 0][exact](th, n, lo, hi, &jb->c, jb->s0, &jb->sh0, jb->h, inc);
        if (!slow) break;  /* sign(vx) was tanh(vx / V_ROLL) exactly at every stage of every model */
    }
}

/* The weighted squared errors out[0..hi-lo) of the models lo..hi-1 (hi - lo <= CHUNK). */
static void bank_chunk(const float *th, Py_ssize_t n, Py_ssize_t lo, Py_ssize_t hi, const job_t *jb, float *out)
{
    float inc[6][CHUNK];
    bank_increments(th, n, lo, hi, jb, inc);
    bank_error(hi - lo, inc, jb->ob, jb->wf, out);
}

/* Size in float32 of the prediction buffer of n models: (nchunks, 6, CHUNK). */
static Py_ssize_t pred_len(Py_ssize_t n) { return ((n + CHUNK - 1) / CHUNK) * 6 * CHUNK; }

/* PyArg_ParseTuple pieces of the entry points that take a bank: theta_soa, n, consts6, state4, u2
 * (JOB_HEAD), dobs6 (JOB_DOBS, not in predict_dynamic), weights6, dt, substeps, nthreads (JOB_TAIL). */
#define JOB_HEAD_FMT "y*n(dddddd)(dddd)(dd)"
#define JOB_HEAD_ARGS &theta, &n, &cs[0], &cs[1], &cs[2], &cs[3], &cs[4], &cs[5], &st[0], &st[1], &st[2], &st[3], \
                      &u[0], &u[1]
#define JOB_DOBS_FMT "(dddddd)"
#define JOB_DOBS_ARGS &dobs[0], &dobs[1], &dobs[2], &dobs[3], &dobs[4], &dobs[5]
#define JOB_TAIL_FMT "(dddddd)dii"
#define JOB_TAIL_ARGS &w[0], &w[1], &w[2], &w[3], &w[4], &w[5], &dt, &substeps, &nthreads

/* What model_pass writes per chunk: the errors (step_dynamic) or the increments (predict_dynamic). */
enum { PASS_ERRORS, PASS_INCREMENTS };

typedef struct { const job_t *jb; const float *th; Py_ssize_t n; float *out; int errors; } model_ctx_t;

static void model_chunk(void *ctx, Py_ssize_t c, int t)
{
    const model_ctx_t *x = (const model_ctx_t *)ctx;
    if (x->errors)
        bank_chunk(x->th, x->n, c * CHUNK, chunk_hi(c, x->n), x->jb, x->out + c * CHUNK);
    else
        bank_increments(x->th, x->n, c * CHUNK, chunk_hi(c, x->n), x->jb, (float (*)[CHUNK])(x->out + c * 6 * CHUNK));
}

/* step_dynamic and predict_dynamic: parse, check the buffers, then every chunk of models on the
 * OpenMP threads (each chunk's result depends on that chunk only, so on no thread count). */
static PyObject *
model_pass(PyObject *args, int what)
{
    Py_buffer theta = {0}, out = {0};
    Py_ssize_t n;
    double cs[6], st[4], u[2], dobs[6] = {0, 0, 0, 0, 0, 0}, w[6], dt;
    int substeps, nthreads, exact_tanh = 0;
    const int errors = what == PASS_ERRORS;
    if (errors ? !PyArg_ParseTuple(args, JOB_HEAD_FMT JOB_DOBS_FMT JOB_TAIL_FMT "w*|p", JOB_HEAD_ARGS, JOB_DOBS_ARGS,
                                   JOB_TAIL_ARGS, &out, &exact_tanh)
               : !PyArg_ParseTuple(args, JOB_HEAD_FMT JOB_TAIL_FMT "w*", JOB_HEAD_ARGS, JOB_TAIL_ARGS, &out))
        return NULL;
    PyObject *ret = NULL;
    job_t jb;
    if (n < 0 || theta.len != (Py_ssize_t)(8 * n * sizeof(float))
        || out.len != (Py_ssize_t)((errors ? n : pred_len(n)) * sizeof(float))) {
        PyErr_SetString(PyExc_ValueError, errors ? "step_dynamic: theta must hold 8*n float32, out n float32"
                                                 : "predict_dynamic: theta must hold 8*n float32, pred "
                                                   "ceil(n/1024)*6*1024 float32");
        goto done;
    }
    if (make_job(&jb, cs, st, u, dobs, w, dt, substeps, nthreads) < 0) goto done;
    jb.force_exact = exact_tanh;
    {
        model_ctx_t x = {&jb, (const float *)theta.buf, n, (float *)out.buf, errors};
        const Py_ssize_t nchunks = (n + CHUNK - 1) / CHUNK;
        Py_BEGIN_ALLOW_THREADS
        for_each_chunk(nchunks, pass_threads(nchunks, jb.nthreads), model_chunk, &x);
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    ret = Py_None;
done:
    PyBuffer_Release(&theta);
    PyBuffer_Release(&out);
    return ret;
}

static PyObject *step_dynamic(PyObject *self, PyObject *args) { return model_pass(args, PASS_ERRORS); }

/* The prediction half of lookback_dynamic: the RK4 increments of all n models from (state, u), written to
 * pred laid out as (nchunks, 6, CHUNK) float32 (model j, component i at [j / CHUNK][i][j % CHUNK]; the
 * tail of the last chunk is not written). */
static PyObject *predict_dynamic(PyObject *self, PyObject *args) { return model_pass(args, PASS_INCREMENTS); }

/* Exact top-K of a float64 array (LookBack.best_k): the k smallest keys in the order (key, index), where
 * a model is left out when its key is not finite or (when `bad` is given) bad[j] != 0.  Parallel over
 * chunks of CHUNK models: each thread keeps a bounded max-heap of its k best (key, index) pairs, the
 * heaps are merged and sorted at the end.  The order (key, index) is total on the kept (finite) keys,
 * so the result does not depend on the thread count.  Finiteness is tested on the bits (fast math
 * cannot drop it). */
typedef struct { double key; Py_ssize_t idx; } kv_t;

static inline int kv_less(const kv_t *a, const kv_t *b)
{
    return a->key < b->key || (a->key == b->key && a->idx < b->idx);
}

static inline int finite_bits(double v)
{
    unsigned long long b;
    memcpy(&b, &v, sizeof b);
    return ((b >> 52) & 0x7ffULL) != 0x7ffULL;
}

static void heap_sift_down(kv_t *h, Py_ssize_t size, Py_ssize_t i)
{
    kv_t x = h[i];
    for (;;) {
        Py_ssize_t c = 2 * i + 1;
        if (c >= size) break;
        if (c + 1 < size && kv_less(&h[c], &h[c + 1])) ++c;  /* the larger child */
        if (!kv_less(&x, &h[c])) break;
        h[i] = h[c];
        i = c;
    }
    h[i] = x;
}

static void heap_sift_up(kv_t *h, Py_ssize_t i)
{
    kv_t x = h[i];
    while (i > 0) {
        Py_ssize_t p = (i - 1) / 2;
        if (!kv_less(&h[p], &x)) break;
        h[i] = h[p];
        i = p;
    }
    h[i] = x;
}

/* Push the models lo..hi-1 into the bounded max-heap h (capacity k, current size *size). */
static void topk_range_at(const double *restrict e, Py_ssize_t off, const int *restrict bad, Py_ssize_t lo,
                          Py_ssize_t hi, Py_ssize_t k, kv_t *h, Py_ssize_t *size);

static void topk_range(const double *restrict e, const int *restrict bad, Py_ssize_t lo, Py_ssize_t hi,
                       Py_ssize_t k, kv_t *h, Py_ssize_t *size)
{
    topk_range_at(e, 0, bad, lo, hi, k, h, size);
}

/* topk_range with the key of model j at e[j - off] (a chunk's own buffer of keys: off = its first model). */
static void topk_range_at(const double *restrict e, Py_ssize_t off, const int *restrict bad, Py_ssize_t lo,
                          Py_ssize_t hi, Py_ssize_t k, kv_t *h, Py_ssize_t *size)
{
    Py_ssize_t sz = *size;
    Py_ssize_t j = lo;
    for (; j < hi && sz < k; ++j) {  /* fill the heap */
        double v = e[j - off];
        if (!finite_bits(v) || (bad != NULL && bad[j] != 0)) continue;
        h[sz].key = v; h[sz].idx = j;
        heap_sift_up(h, sz);
        ++sz;
    }
    double thr = sz > 0 ? h[0].key : 0.0;  /* the worst kept key (finite) */
    for (; j < hi; ++j) {
        double v = e[j - off];
        if (!(v <= thr)) continue;  /* the common case; +inf and larger keys (and NaN) leave here */
        if (!finite_bits(v) || (bad != NULL && bad[j] != 0)) continue;
        if (v < thr || j < h[0].idx) {  /* j > every kept index of this range, but not of earlier ones */
            h[0].key = v; h[0].idx = j;
            heap_sift_down(h, sz, 0);
            thr = h[0].key;
        }
    }
    *size = sz;
}

static int kv_cmp(const void *a, const void *b)
{
    const kv_t *x = (const kv_t *)a, *y = (const kv_t *)b;
    return kv_less(x, y) ? -1 : (kv_less(y, x) ? 1 : 0);
}

/* The per-thread heaps of a top-K pass: nt heaps of capacity k, all empty; -1 (MemoryError set) when out of
 * memory (what was allocated is freed by the caller's PyMem_RawFree of both). */
static int heaps_new(int nt, Py_ssize_t k, kv_t **heaps, Py_ssize_t **sizes)
{
    *heaps = (kv_t *)PyMem_RawMalloc((size_t)nt * (size_t)k * sizeof(kv_t));
    *sizes = (Py_ssize_t *)PyMem_RawCalloc((size_t)nt, sizeof(Py_ssize_t));
    if (*heaps == NULL || *sizes == NULL) { PyErr_NoMemory(); return -1; }
    return 0;
}

/* Merge the per-thread heaps (heaps + t * k, sizes[t] entries each, t < nt): pack them, sort by
 * (key, index), write the indices of the first min(k, total) to out; returns how many. */
static Py_ssize_t merge_heaps(kv_t *heaps, const Py_ssize_t *sizes, int nt, Py_ssize_t k, long long *out)
{
    Py_ssize_t m = 0;
    for (int t = 0; t < nt; ++t) {
        for (Py_ssize_t i = 0; i < sizes[t]; ++i) heaps[m + i] = heaps[(Py_ssize_t)t * k + i];
        m += sizes[t];
    }
    qsort(heaps, (size_t)m, sizeof(kv_t), kv_cmp);
    if (m > k) m = k;
    for (Py_ssize_t i = 0; i < m; ++i) out[i] = (long long)heaps[i].idx;
    return m;
}

/* The inputs and outputs of window_pass (see there), k and the per-thread heaps only with top-K. */
typedef struct {
    const job_t *jb;
    const float *th, *pred;
    Py_ssize_t n, k;
    float *rw;
    double *sm;
    int *bd, subtract_old;
    kv_t *heaps;
    Py_ssize_t *sizes;
    chunk_res_t *res;
    const float *old[RECENT_MAX];  /* recent top-K (nold > 0): the older ring rows, newest first */
    int nold;
    Py_ssize_t k2;
    kv_t *heaps2;
    Py_ssize_t *sizes2;
} window_ctx_t;

/* The recent sums of one chunk (LookBack.recent_errors): the new row plus the older rows, newest first, in
 * float64 and in that order ((new + old0) + old1 + ...), as the numpy code it replaces adds them; compiled
 * without fast math so that the order stays. */
BANK_CLONES NO_FAST_MATH static void
recent_chunk(Py_ssize_t lo, Py_ssize_t m, const float *restrict rw, const float *const *old, int nold,
             double *restrict out)
{
    for (Py_ssize_t j = 0; j < m; ++j) out[j] = (double)rw[lo + j] + (double)old[0][lo + j];
    for (int r = 1; r < nold; ++r)
        for (Py_ssize_t j = 0; j < m; ++j) out[j] += (double)old[r][lo + j];
}

/* One chunk of window_pass: the errors (from pred, or the fused kernel), the window bookkeeping, and the
 * top-K of the updated sums into thread t's heap (with top-K) while they are in cache (each thread sees its
 * chunks in increasing order, as topk_range expects). */
static void window_one_chunk(void *ctx, Py_ssize_t c, int t)
{
    const window_ctx_t *x = (const window_ctx_t *)ctx;
    float e[CHUNK];
    const Py_ssize_t lo = c * CHUNK, hi = chunk_hi(c, x->n);
    if (x->pred != NULL)
        bank_error(hi - lo, (float (*)[CHUNK])(x->pred + c * 6 * CHUNK), x->jb->ob, x->jb->wf, e);
    else
        bank_chunk(x->th, x->n, lo, hi, x->jb, e);
    window_chunk(lo, hi - lo, e, x->rw, x->sm, x->bd, x->subtract_old, &x->res[c]);
    if (x->heaps != NULL) topk_range(x->sm, x->bd, lo, hi, x->k, x->heaps + (Py_ssize_t)t * x->k, x->sizes + t);
    if (x->heaps2 != NULL) {  /* the recent top-K: the new row is in cache now */
        double e2[CHUNK];
        recent_chunk(lo, hi - lo, x->rw, x->old, x->nold, e2);
        topk_range_at(e2, lo, NULL, lo, hi, x->k2, x->heaps2 + (Py_ssize_t)t * x->k2, x->sizes2 + t);
    }
}

/* The window pass shared by lookback_dynamic (pred == NULL: the errors of each chunk computed from theta by
 * bank_chunk, fused) and window_pred_dynamic (pred != NULL: the errors from the increments predict_dynamic
 * stored, by the same bank_error, so the same float32 arithmetic on the same values: bit-identical).  Then
 * window_chunk, the optional top-K (k of them into tk_out), the argmin over chunks.  Called with the buffers
 * validated and the GIL held (released around the parallel part).  Returns the tuple of lookback_dynamic or
 * NULL. */
/* The recent top-K of a window pass (window_call): the older ring rows, newest first, and where its k2 indices go. */
typedef struct { const float *old[RECENT_MAX]; int nold; Py_ssize_t k2; long long *out; } recent_t;

static PyObject *
window_pass(const job_t *jb, const float *th, const float *pred, Py_ssize_t n, float *rw, double *sm, int *bd,
            int subtract_old, long long *tk_out, Py_ssize_t k, const recent_t *rc)
{
    PyObject *ret = NULL;
    const int have_tk = tk_out != NULL;
    const Py_ssize_t nchunks = (n + CHUNK - 1) / CHUNK;
    const int nt = pass_threads(nchunks, jb->nthreads);
    chunk_res_t *res = (chunk_res_t *)PyMem_RawMalloc((size_t)(nchunks > 0 ? nchunks : 1) * sizeof(chunk_res_t));
    kv_t *heaps = NULL, *heaps2 = NULL;
    Py_ssize_t *sizes = NULL, *sizes2 = NULL;
    if (res == NULL) { PyErr_NoMemory(); goto done; }
    if (have_tk && heaps_new(nt, k, &heaps, &sizes) < 0) goto done;
    if (rc != NULL && heaps_new(nt, rc->k2, &heaps2, &sizes2) < 0) goto done;
    Py_ssize_t m = 0, m2 = 0;
    window_ctx_t x = {jb, th, pred, n, k, rw, sm, bd, subtract_old, heaps, sizes, res, {NULL}, 0, 0, heaps2, sizes2};
    if (rc != NULL) {
        for (int r = 0; r < rc->nold; ++r) x.old[r] = rc->old[r];
        x.nold = rc->nold;
        x.k2 = rc->k2;
    }
    Py_BEGIN_ALLOW_THREADS
    for_each_chunk(nchunks, nt, window_one_chunk, &x);
    if (have_tk) m = merge_heaps(heaps, sizes, nt, k, tk_out);
    if (rc != NULL) m2 = merge_heaps(heaps2, sizes2, nt, rc->k2, rc->out);
    Py_END_ALLOW_THREADS
    {
        Py_ssize_t nbad = 0;
        for (Py_ssize_t c = 0; c < nchunks; ++c) nbad += res[c].nbad;
        const Py_ssize_t idx = window_argmin(res, nchunks, n, sm, bd);
        if (rc != NULL) ret = Py_BuildValue("nnnn", idx, nbad, m, m2);
        else ret = have_tk ? Py_BuildValue("nnn", idx, nbad, m) : Py_BuildValue("nn", idx, nbad);
    }
done:
    PyMem_RawFree(res);
    PyMem_RawFree(heaps);
    PyMem_RawFree(sizes);
    PyMem_RawFree(heaps2);
    PyMem_RawFree(sizes2);
    return ret;
}

/* The window part shared by lookback_dynamic and window_pred_dynamic: the optional topk_out buffer, the
 * checks of the window buffers, window_pass (see there for th and pred). */
static PyObject *
window_call(const char *who, const job_t *jb, const float *th, const float *pred, Py_ssize_t n, Py_buffer *row,
            Py_buffer *sum, Py_buffer *bad, int subtract_old, PyObject *tk_obj, PyObject *rc_obj)
{
    Py_buffer tko = {0}, ring = {0}, rco = {0};
    PyObject *rows = NULL;
    const int have_tk = tk_obj != Py_None, have_rc = rc_obj != Py_None;
    if (have_tk && PyObject_GetBuffer(tk_obj, &tko, PyBUF_WRITABLE) < 0) return NULL;
    if (have_rc && !PyArg_ParseTuple(rc_obj, "y*O!w*", &ring, &PyTuple_Type, &rows, &rco)) {
        if (have_tk) PyBuffer_Release(&tko);
        return NULL;
    }
    const Py_ssize_t k = have_tk ? tko.len / (Py_ssize_t)sizeof(long long) : 0;
    PyObject *ret = NULL;
    recent_t rc = {{NULL}, 0, 0, NULL};
    int rc_ok = 1;
    if (have_rc) {  /* the ring (W, n) float32, the older rows' indices in it (1..RECENT_MAX), out int64 (k2,) */
        const Py_ssize_t rowb = n * (Py_ssize_t)sizeof(float), nr = PyTuple_GET_SIZE(rows);
        const Py_ssize_t W = rowb > 0 ? ring.len / rowb : 0;
        rc.k2 = rco.len / (Py_ssize_t)sizeof(long long);
        rc.out = (long long *)rco.buf;
        rc.nold = (int)nr;
        rc_ok = rowb > 0 && ring.len == W * rowb && nr >= 1 && nr <= RECENT_MAX && rc.k2 >= 1 && rc.k2 <= n
                && rco.len == rc.k2 * (Py_ssize_t)sizeof(long long);
        for (Py_ssize_t r = 0; rc_ok && r < nr; ++r) {
            const Py_ssize_t i = PyLong_AsSsize_t(PyTuple_GET_ITEM(rows, r));
            if (i < 0 || i >= W) rc_ok = 0;
            else rc.old[r] = (const float *)ring.buf + i * n;
        }
        PyErr_Clear();
    }
    if (n < 0 || row->len != (Py_ssize_t)(n * sizeof(float)) || sum->len != (Py_ssize_t)(n * sizeof(double))
        || bad->len != (Py_ssize_t)(n * sizeof(int))
        || (have_tk && (k < 1 || k > n || tko.len != k * (Py_ssize_t)sizeof(long long))) || !rc_ok) {
        PyErr_Format(PyExc_ValueError, "%s: row must hold n float32, sum n float64, bad n int32, topk_out 1..n int64, "
                     "recent (ring (W, n) float32, (1..64 row indices < W), out 1..n int64)", who);
    } else {
        ret = window_pass(jb, th, pred, n, (float *)row->buf, (double *)sum->buf, (int *)bad->buf, subtract_old,
                          have_tk ? (long long *)tko.buf : NULL, k, have_rc ? &rc : NULL);
    }
    if (have_tk) PyBuffer_Release(&tko);
    if (have_rc) {
        PyBuffer_Release(&ring);
        PyBuffer_Release(&rco);
    }
    return ret;
}

/* lookback_dynamic (from_pred = 0: the errors computed from theta, fused) and window_pred_dynamic
 * (from_pred = 1: the errors from the increments predict_dynamic stored in pred): parse, check the source
 * buffer, then window_call. */
static PyObject *
window_entry(PyObject *args, int from_pred)
{
    Py_buffer theta = {0}, pred = {0}, row = {0}, sum = {0}, bad = {0};
    PyObject *tk_obj = Py_None, *rc_obj = Py_None;
    Py_ssize_t n;
    double cs[6], st[4], u[2], dobs[6], w[6], dt;
    int substeps, nthreads, subtract_old;
    if (from_pred ? !PyArg_ParseTuple(args, "y*n" JOB_DOBS_FMT "(dddddd)iw*w*w*p|OO", &pred, &n, JOB_DOBS_ARGS, &w[0],
                                      &w[1], &w[2], &w[3], &w[4], &w[5], &nthreads, &row, &sum, &bad, &subtract_old,
                                      &tk_obj, &rc_obj)
                  : !PyArg_ParseTuple(args, JOB_HEAD_FMT JOB_DOBS_FMT JOB_TAIL_FMT "w*w*w*p|OO", JOB_HEAD_ARGS,
                                      JOB_DOBS_ARGS, JOB_TAIL_ARGS, &row, &sum, &bad, &subtract_old, &tk_obj, &rc_obj))
        return NULL;
    PyObject *ret = NULL;
    job_t jb;
    memset(&jb, 0, sizeof jb);
    if (from_pred) {  /* only the observation, the weights and the threads matter */
        set_obs(&jb, dobs, w);
        jb.nthreads = nthreads < 1 ? 1 : nthreads;
    }
    if (n < 0 || (from_pred ? pred.len != (Py_ssize_t)(pred_len(n) * sizeof(float))
                            : theta.len != (Py_ssize_t)(8 * n * sizeof(float))))
        PyErr_SetString(PyExc_ValueError, from_pred ? "window_pred_dynamic: pred must hold ceil(n/1024)*6*1024 float32"
                                                    : "lookback_dynamic: theta must hold 8*n float32");
    else if (from_pred || make_job(&jb, cs, st, u, dobs, w, dt, substeps, nthreads) == 0)
        ret = window_call(from_pred ? "window_pred_dynamic" : "lookback_dynamic", &jb, (const float *)theta.buf,
                          (const float *)pred.buf, n, &row, &sum, &bad, subtract_old, tk_obj, rc_obj);
    PyBuffer_Release(&theta);
    PyBuffer_Release(&pred);
    PyBuffer_Release(&row);
    PyBuffer_Release(&sum);
    PyBuffer_Release(&bad);
    return ret;
}

static PyObject *lookback_dynamic(PyObject *self, PyObject *args) { return window_entry(args, 0); }

/* The feedback half: lookback_dynamic's window pass with the errors from the increments in pred (of
 * predict_dynamic with the same weights) against dobs. */
static PyObject *window_pred_dynamic(PyObject *self, PyObject *args) { return window_entry(args, 1); }

typedef struct { const double *e; const int *bad; Py_ssize_t n, k; kv_t *heaps; Py_ssize_t *sizes; } topk_ctx_t;

static void topk_chunk(void *ctx, Py_ssize_t c, int t)
{
    const topk_ctx_t *x = (const topk_ctx_t *)ctx;
    topk_range(x->e, x->bad, c * CHUNK, chunk_hi(c, x->n), x->k, x->heaps + (Py_ssize_t)t * x->k, x->sizes + t);
}

static PyObject *
topk_f64(PyObject *self, PyObject *args)
{
    Py_buffer e = {0}, out = {0};
    PyObject *bad_obj;
    Py_buffer bad = {0};
    int have_bad = 0, nthreads;
    Py_ssize_t k;
    if (!PyArg_ParseTuple(args, "y*Oniw*", &e, &bad_obj, &k, &nthreads, &out))
        return NULL;
    PyObject *ret = NULL;
    kv_t *heaps = NULL;
    Py_ssize_t *sizes = NULL;
    const Py_ssize_t n = e.len / (Py_ssize_t)sizeof(double);
    if (bad_obj != Py_None) {
        if (PyObject_GetBuffer(bad_obj, &bad, PyBUF_SIMPLE) < 0) goto done;
        have_bad = 1;
    }
    if (e.len != n * (Py_ssize_t)sizeof(double) || (have_bad && bad.len != n * (Py_ssize_t)sizeof(int))) {
        PyErr_SetString(PyExc_ValueError, "topk_f64: e must hold n float64 and bad n int32");
        goto done;
    }
    if (k < 1) {
        PyErr_SetString(PyExc_ValueError, "topk_f64: k must be >= 1");
        goto done;
    }
    if (k > n) k = n;
    if (out.len < k * (Py_ssize_t)sizeof(long long)) {
        PyErr_SetString(PyExc_ValueError, "topk_f64: out must hold at least min(k, n) int64");
        goto done;
    }
    if (n == 0) { ret = PyLong_FromLong(0); goto done; }
    {
        const Py_ssize_t nchunks = (n + CHUNK - 1) / CHUNK;
        /* small arrays (under two chunks per thread): one thread */
        const int nt = nchunks < 2 * (Py_ssize_t)nthreads ? 1 : pass_threads(nchunks, nthreads);
        if (heaps_new(nt, k, &heaps, &sizes) < 0) goto done;
        topk_ctx_t x = {(const double *)e.buf, have_bad ? (const int *)bad.buf : NULL, n, k, heaps, sizes};
        Py_ssize_t m;
        Py_BEGIN_ALLOW_THREADS
        for_each_chunk(nchunks, nt, topk_chunk, &x);
        m = merge_heaps(heaps, sizes, nt, k, (long long *)out.buf);
        Py_END_ALLOW_THREADS
        ret = PyLong_FromSsize_t(m);
    }
done:
    PyMem_RawFree(heaps);
    PyMem_RawFree(sizes);
    if (have_bad) PyBuffer_Release(&bad);
    PyBuffer_Release(&e);
    PyBuffer_Release(&out);
    return ret;
}

/* Test entry point: the kernel's inline approximations on a float32 array (0: atan, 1: sin,
 * 2: atan(x / x2) for x2 > 0 (slip angles), 3: sin of a small angle, 4: its cos). */
BANK_CLONES static void approx_loop(int which, Py_ssize_t n, const float *restrict x, const float *restrict x2,
                                    float *restrict y)
{
    float sd, cd;
    switch (which) {
    case 0: for (Py_ssize_t j = 0; j < n; ++j) y[j] = fast_atan(x[j]); break;
    case 1: for (Py_ssize_t j = 0; j < n; ++j) y[j] = fast_sin(x[j]); break;
    case 2: for (Py_ssize_t j = 0; j < n; ++j) y[j] = fast_atan_ratio(x[j], x2[j]); break;
    case 3: for (Py_ssize_t j = 0; j < n; ++j) { small_sincos(x[j], &sd, &cd); y[j] = sd; } break;
    default: for (Py_ssize_t j = 0; j < n; ++j) { small_sincos(x[j], &sd, &cd); y[j] = cd; } break;
    }
}

static PyObject *
approx(PyObject *self, PyObject *args)
{
    Py_buffer x = {0}, y = {0}, x2 = {0};
    int which;
    if (!PyArg_ParseTuple(args, "iy*w*|y*", &which, &x, &y, &x2)) return NULL;
    PyObject *ret = NULL;
    if (x.len != y.len || x.len % (Py_ssize_t)sizeof(float) != 0 || which < 0 || which > 4
        || (which == 2) != (x2.buf != NULL) || (which == 2 && x2.len != x.len)) {
        PyErr_SetString(PyExc_ValueError, "approx: which in 0..4, x, out (and x2 for which = 2 only) the same "
                                          "number of float32");
    } else {
        approx_loop(which, x.len / (Py_ssize_t)sizeof(float), (const float *)x.buf, (const float *)x2.buf,
                    (float *)y.buf);
        Py_INCREF(Py_None);
        ret = Py_None;
    }
    PyBuffer_Release(&x);
    PyBuffer_Release(&y);
    if (x2.buf != NULL) PyBuffer_Release(&x2);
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
     "nthreads, out, exact_tanh=False) -> None: weighted squared one-step errors of n dynamic-bicycle models "
     "(float32); exact_tanh (tests) forces the tanhf path the kernel otherwise takes only where |vx| < 0.1."},
    {"approx", approx, METH_VARARGS,
     "approx(which, x float32, out float32, x2 float32 = None) -> None: the kernel's inline atan (which = 0), "
     "sin (1), atan(x / x2) for x2 > 0 (2), small-angle sin (3) and cos (4) (tests)."},
    {"lookback_dynamic", lookback_dynamic, METH_VARARGS,
     "lookback_dynamic(theta_soa, n, consts6, state4, u2, dobs6, weights6, dt, substeps, nthreads, row, sum, bad, "
     "subtract_old, topk_out=None, recent=None) -> (argmin or -1, n_nonfinite[, m[, m2]]): the errors of step_dynamic "
     "written into the ring row (non-finite -> inf), with the window sum (float64) and the non-finite counts (int32) "
     "updated in place; with topk_out (int64 (k,)) also the top-k of topk_f64(sum, bad, k) written there (m of them); "
     "with recent = (ring (W, n) float32, (older row indices, newest first), out int64 (k2,)) also the top-k2 of "
     "topk_f64(row + ring[i0] + ring[i1] ... in float64, None, k2) written to out (m2 of them; topk_out is then "
     "needed, None gives m = 0)."},
    {"predict_dynamic", predict_dynamic, METH_VARARGS,
     "predict_dynamic(theta_soa, n, consts6, state4, u2, weights6, dt, substeps, nthreads, pred) -> None: the RK4 "
     "increments of the n models (the prediction half of lookback_dynamic) into pred, float32 laid out "
     "(ceil(n/1024), 6, 1024): model j, component i at [j // 1024, i, j % 1024]."},
    {"window_pred_dynamic", window_pred_dynamic, METH_VARARGS,
     "window_pred_dynamic(pred, n, dobs6, weights6, nthreads, row, sum, bad, subtract_old, topk_out=None, "
     "recent=None) -> as "
     "lookback_dynamic, with the errors from the increments predict_dynamic stored in pred (bit-identical)."},
    {"topk_f64", topk_f64, METH_VARARGS,
     "topk_f64(e float64 (n,), bad int32 (n,) or None, k, nthreads, out int64 (>= min(k, n),)) -> m: the indices "
     "of the m <= k smallest finite e (bad == 0) written to out in the order (e, index)."},
    {"build_info", build_info, METH_NOARGS, "How the module was compiled (OpenMP, target clones, fast math)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_bank_c", "Compiled model-bank kernel (float32).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__bank_c(void) { return PyModule_Create(&moddef); }
