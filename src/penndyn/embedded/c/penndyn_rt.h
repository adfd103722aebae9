/* penndyn runtime: the kernels of a generated Lagrangian torque.
 *
 * C99 plus two GNU extensions where the target has them (AVR's __flash named address
 * space, the aligned attribute). No libc call, no malloc: every buffer is static, every
 * weight is const data that the linker places in flash. Build with -ffp-contract=off so
 * that float results equal penndyn's numpy reference (penndyn/quant/_f32math.py), and
 * with -fno-tree-loop-distribute-patterns so that gcc turns no loop into a memset call.
 */
#ifndef PENNDYN_RT_H
#define PENNDYN_RT_H

#include <stdint.h>

#if defined(__AVR__)
#  if defined(PD_ROM_MEMX)
#    define PD_ROM const __memx      /* more than 64 KB of constants: 24-bit flash pointers */
#  else
#    define PD_ROM const __flash     /* read with LPM, never copied to SRAM */
#  endif
#else
#  define PD_ROM const
#endif
#define PD_ALIGN __attribute__((aligned(4)))

#if defined(__ARM_FEATURE_SIMD32) && defined(__ARM_FEATURE_DSP)
#  include <arm_acle.h>              /* compiler intrinsics (SXTB16, SMLAD), not libc */
#  define PD_SIMD32 1
#endif

/* ---- float32 math (no libm) ------------------------------------------------------- */
typedef union { float f; int32_t i; } pd_bits;

static inline int32_t pd_round(float y) { return (int32_t)(y >= 0.0f ? y + 0.5f : y - 0.5f); }

/* real -> int8 code: round(clamp(x * inv, -127, 127)) */
static inline int8_t pd_quant(float x, float inv) {
    float y = x * inv;
    if (y > 127.0f) y = 127.0f;
    if (y < -127.0f) y = -127.0f;
    return (int8_t)pd_round(y);
}

/* real -> int16 code of a network input: round(clamp(x * inv, -32767, 32767)) */
static inline int16_t pd_quant16(float x, float inv) {
    float y = x * inv;
    if (y > 32767.0f) y = 32767.0f;
    if (y < -32767.0f) y = -32767.0f;
    return (int16_t)pd_round(y);
}

/* x = k ln2 + r: returns expm1(r) and sets *two_k = 2^k; x clamped to [-87, 88] */
static float pd_expm1_parts(float x, float *two_k) {
    if (x < -87.0f) x = -87.0f;
    if (x > 88.0f) x = 88.0f;
    float kf = x * 1.44269502f;
    int32_t k = pd_round(kf);
    float k32 = (float)k;
    float r = (x - k32 * 0.693145752f) - k32 * 1.42860677e-06f;
    float p = 0.000198412701f;
    p = p * r + 0.00138888892f;
    p = p * r + 0.00833333377f;
    p = p * r + 0.0416666679f;
    p = p * r + 0.166666672f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    pd_bits b;
    b.i = (int32_t)(k + 127) << 23;
    *two_k = b.f;
    return p * r;
}

static float pd_exp(float x) { float s; float e = pd_expm1_parts(x, &s); return s * (1.0f + e); }

static float pd_log1p_small(float t) {  /* log(1 + t), 0 <= t <= 1 */
    float s = t / (2.0f + t);
    float s2 = s * s;
    float p = 0.0769230798f;
    p = p * s2 + 0.0909090936f;
    p = p * s2 + 0.111111112f;
    p = p * s2 + 0.142857149f;
    p = p * s2 + 0.200000003f;
    p = p * s2 + 0.333333343f;
    p = p * s2 + 1.0f;
    return 2.0f * (s * p);
}

static inline float pd_abs(float x) { return x < 0.0f ? -x : x; }

static float pd_softplus(float x) {
    return (x > 0.0f ? x : 0.0f) + pd_log1p_small(pd_exp(-pd_abs(x)));
}

static float pd_sigmoid(float x) {
    float t = pd_exp(-pd_abs(x));
    return x >= 0.0f ? 1.0f / (1.0f + t) : t / (1.0f + t);
}

static float pd_tanh(float x) {
    float a = pd_abs(x), s;
    if (a > 9.0f) a = 9.0f;
    float em1 = pd_expm1_parts(-2.0f * a, &s);
    float e = s * em1 + (s - 1.0f);
    float t = -e / (2.0f + e);
    return x < 0.0f ? -t : t;
}

/* ---- fixed point -------------------------------------------------------------------- */
static inline int32_t pd_sat(int64_t v, int32_t lo, int32_t hi) {
    return v < lo ? lo : (v > hi ? hi : (int32_t)v);
}

/* x * mult / 2^shift, rounded, saturated to int32. For shift >= 32 (multipliers under
 * 0.5, the common case): a rounding high multiply (SMMULR on the Cortex-M4), then a
 * rounding right shift by shift - 32 in 32 bits; otherwise one 64-bit rounding shift.
 * penndyn.quant.requantize is the reference. */
static inline int32_t pd_rq(int32_t x, int32_t mult, int8_t shift) {
    if (shift < 32) {
        int64_t p = ((int64_t)x * mult + ((int64_t)1 << (shift - 1))) >> shift;
        return pd_sat(p, INT32_MIN, INT32_MAX);
    }
    int32_t hi = (int32_t)(((int64_t)x * mult + ((int64_t)1 << 31)) >> 32);
    if (shift == 32) return hi;
    int8_t s = (int8_t)(shift - 32);  /* |hi| < 2^30 and s <= 30: no overflow in int32 */
    return (hi + ((int32_t)1 << (s - 1))) >> s;
}

/* interpolated table value at a 16-bit pre-activation, in 1/256 of a table unit */
static inline int32_t pd_lut(PD_ROM int16_t *table, int32_t a16) {
    int32_t u = a16 + 32768;
    int32_t i = u >> 8, f = u & 255;
    int32_t lo = table[i];
    return lo * 256 + ((int32_t)table[i + 1] - lo) * f;
}

/* ---- int8 dot products: acc[o] = bias[o] + sum_i W[o][i] x[i] --------------------------
 * W is row-major with `cols` a multiple of 4 (zero padded), x has `cols` entries. */
#if defined(PD_SIMD32)
/* x (int8 or int16 codes) as pairs for SXTB16/SMLAD, interleaved: p[2j] = (x[4j], x[4j+2]),
 * p[2j+1] = (x[4j+1], x[4j+3]) */
#define PD_PACK(x, cols, p) \
    for (int j = 0; j < (cols) / 4; ++j) { \
        (p)[2 * j] = (uint16_t)(x)[4 * j] | ((uint32_t)(uint16_t)(x)[4 * j + 2] << 16); \
        (p)[2 * j + 1] = (uint16_t)(x)[4 * j + 1] | ((uint32_t)(uint16_t)(x)[4 * j + 3] << 16); \
    }
static uint32_t pd_xp[PD_MAX_COLS / 2];
#endif

#if defined(PD_SIMD32)
/* SMLAD kernels: two rows at a time, so that each packed input word is loaded once for
 * both rows; four weights per 32-bit load, two multiply-accumulates per instruction. */
/* bytes 1 and 3, sign-extended: SXTB16 with its built-in rotation, one instruction */
static inline uint32_t pd_sxtb16_ror8(uint32_t w) {
    uint32_t r;
    __asm__("sxtb16 %0, %1, ror #8" : "=r"(r) : "r"(w));
    return r;
}
static void pd_rows_simd(PD_ROM int8_t *W, PD_ROM int32_t *bias, int rows, int cols,
                         const uint32_t *xp, int32_t *acc) {
    int words = cols / 4, o = 0;
    const uint32_t *w32 = (const uint32_t *)W;
    for (; o + 1 < rows; o += 2) {
        const uint32_t *r0 = w32 + (int32_t)o * words, *r1 = r0 + words;
        const uint32_t *p = xp, *end = xp + 2 * words;
        int32_t a0 = bias ? bias[o] : 0, a1 = bias ? bias[o + 1] : 0;
        while (p < end) {
            uint32_t w0 = *r0++, w1 = *r1++, e = p[0], d = p[1];
            a0 = __smlad(__sxtb16(w0), e, a0);
            a1 = __smlad(__sxtb16(w1), e, a1);
            a0 = __smlad(pd_sxtb16_ror8(w0), d, a0);
            a1 = __smlad(pd_sxtb16_ror8(w1), d, a1);
            p += 2;
        }
        acc[o] = a0;
        acc[o + 1] = a1;
    }
    for (; o < rows; ++o) {
        const uint32_t *r0 = w32 + (int32_t)o * words;
        int32_t a0 = bias ? bias[o] : 0;
        for (int j = 0; j < words; ++j) {
            a0 = __smlad(__sxtb16(r0[j]), xp[2 * j], a0);
            a0 = __smlad(pd_sxtb16_ror8(r0[j]), xp[2 * j + 1], a0);
        }
        acc[o] = a0;
    }
}
#endif

/* acc = bias + W x for int8 or int16 codes x; PROD holds one product (int16_t for int8
 * codes, int32_t for int16 codes: int is 16 bits on the AVR) */
#if defined(PD_SIMD32)
#define PD_MV(x, PROD) \
    PD_PACK(x, cols, pd_xp) \
    pd_rows_simd(W, bias, rows, cols, pd_xp, acc);
#else
#define PD_MV(x, PROD) \
    for (int o = 0; o < rows; ++o) { \
        int32_t a = bias ? bias[o] : 0; \
        PD_ROM int8_t *row = W + (int32_t)o * cols; \
        for (int i = 0; i < cols; ++i) a += (PROD)row[i] * (x)[i]; \
        acc[o] = a; \
    }
#endif
static void pd_mv_i8(PD_ROM int8_t *W, PD_ROM int32_t *bias, int rows, int cols,
                     const int8_t *x, int32_t *acc) {
    PD_MV(x, int16_t)
}

/* the first layer: int8 weights against the network's int16 input */
static void pd_mv_i16(PD_ROM int8_t *W, PD_ROM int32_t *bias, int rows, int cols,
                      const int16_t *x, int32_t *acc) {
    PD_MV(x, int32_t)
}

/* the same rows against two vectors (value and tangent) */
#if defined(PD_SIMD32)
/* x and dx packed together, (x even, x odd, dx even, dx odd) per 4 columns, so that each
 * weight word is loaded and unpacked once for both vectors and both rows */
static uint32_t pd_xd[PD_MAX_COLS];
#endif
#if defined(PD_SIMD32)
/* x and dx (int8 or int16 codes) into pd_xd */
#define PD_PACK2(x, dx, words) \
    for (int j = 0; j < (words); ++j) { \
        pd_xd[4 * j] = (uint16_t)(x)[4 * j] | ((uint32_t)(uint16_t)(x)[4 * j + 2] << 16); \
        pd_xd[4 * j + 1] = (uint16_t)(x)[4 * j + 1] | ((uint32_t)(uint16_t)(x)[4 * j + 3] << 16); \
        pd_xd[4 * j + 2] = (uint16_t)(dx)[4 * j] | ((uint32_t)(uint16_t)(dx)[4 * j + 2] << 16); \
        pd_xd[4 * j + 3] = (uint16_t)(dx)[4 * j + 1] | ((uint32_t)(uint16_t)(dx)[4 * j + 3] << 16); \
    }
static void pd_rows2_simd(PD_ROM int8_t *W, PD_ROM int32_t *bias, int rows, int cols,
                          int32_t *acc, int32_t *accd) {
    int words = cols / 4, o = 0;
    const uint32_t *w32 = (const uint32_t *)W;
    for (; o + 1 < rows; o += 2) {
        const uint32_t *r0 = w32 + (int32_t)o * words, *r1 = r0 + words;
        const uint32_t *p = pd_xd, *end = pd_xd + 4 * words;
        int32_t a0 = bias[o], a1 = bias[o + 1], d0 = 0, d1 = 0;
        while (p < end) {
            uint32_t w0 = *r0++, w1 = *r1++;
            uint32_t e0 = __sxtb16(w0), e1 = __sxtb16(w1);
            uint32_t v = p[0];
            a0 = __smlad(e0, v, a0);
            a1 = __smlad(e1, v, a1);
            v = p[2];
            d0 = __smlad(e0, v, d0);
            d1 = __smlad(e1, v, d1);
            e0 = pd_sxtb16_ror8(w0);
            e1 = pd_sxtb16_ror8(w1);
            v = p[1];
            a0 = __smlad(e0, v, a0);
            a1 = __smlad(e1, v, a1);
            v = p[3];
            d0 = __smlad(e0, v, d0);
            d1 = __smlad(e1, v, d1);
            p += 4;
        }
        acc[o] = a0; acc[o + 1] = a1; accd[o] = d0; accd[o + 1] = d1;
    }
    for (; o < rows; ++o) {
        const uint32_t *r0 = w32 + (int32_t)o * words;
        int32_t a0 = bias[o], d0 = 0;
        for (int j = 0; j < words; ++j) {
            uint32_t e0 = __sxtb16(r0[j]), o0 = pd_sxtb16_ror8(r0[j]);
            a0 = __smlad(o0, pd_xd[4 * j + 1], __smlad(e0, pd_xd[4 * j], a0));
            d0 = __smlad(o0, pd_xd[4 * j + 3], __smlad(e0, pd_xd[4 * j + 2], d0));
        }
        acc[o] = a0; accd[o] = d0;
    }
}
#endif
/* acc = bias + W x and accd = W dx for int8 or int16 codes x, dx; PROD holds one product
 * (int16_t for int8 codes, int32_t for int16 codes: int is 16 bits on the AVR) */
#if defined(PD_SIMD32)
#define PD_MV2(x, dx, PROD) \
    PD_PACK2(x, dx, cols / 4) \
    pd_rows2_simd(W, bias, rows, cols, acc, accd);
#else
#define PD_MV2(x, dx, PROD) \
    for (int o = 0; o < rows; ++o) { \
        int32_t a = bias[o], d = 0; \
        PD_ROM int8_t *row = W + (int32_t)o * cols; \
        for (int i = 0; i < cols; ++i) { \
            PROD w = row[i]; \
            a += w * (x)[i]; \
            d += w * (dx)[i]; \
        } \
        acc[o] = a; \
        accd[o] = d; \
    }
#endif
static void pd_mv2_i8(PD_ROM int8_t *W, PD_ROM int32_t *bias, int rows, int cols,
                      const int8_t *x, const int8_t *dx, int32_t *acc, int32_t *accd) {
    PD_MV2(x, dx, int16_t)
}

/* the first layer of the mass network: int16 input and tangent */
static void pd_mv2_i16(PD_ROM int8_t *W, PD_ROM int32_t *bias, int rows, int cols,
                       const int16_t *x, const int16_t *dx, int32_t *acc, int32_t *accd) {
    PD_MV2(x, dx, int32_t)
}

/* hidden layer: 16-bit pre-activation, activation and slope from the tables, tangent */
static void pd_hidden_i8(const int32_t *acc, const int32_t *accd, int rows, int cols_next,
                         PD_ROM int32_t *act_mult, PD_ROM int8_t *act_shift,
                         PD_ROM int16_t *values, PD_ROM int16_t *slopes,
                         PD_ROM int32_t *tan_mult, PD_ROM int8_t *tan_shift,
                         int8_t *z, int8_t *dz, int16_t *slope) {
    for (int o = 0; o < rows; ++o) {
        int32_t a16 = pd_sat(pd_rq(acc[o], act_mult[o], act_shift[o]), -32768, 32767);
        z[o] = (int8_t)pd_sat((pd_lut(values, a16) + 32768) >> 16, -127, 127);
        if (accd) {
            int32_t s = (pd_lut(slopes, a16) + 128) >> 8;
            int32_t t = pd_rq(accd[o], tan_mult[o], tan_shift[o]);
            slope[o] = (int16_t)s;
            dz[o] = (int8_t)pd_sat(((int64_t)t * s + 16384) >> 15, -127, 127);
        }
    }
    for (int o = rows; o < cols_next; ++o) {
        z[o] = 0;
        if (accd) dz[o] = 0;
    }
}

/* reverse step through a hidden layer: u = requantize(acc * slope), zero padded */
static void pd_reverse_i8(const int32_t *acc, const int16_t *slope, int rows, int cols,
                          PD_ROM int32_t *mult, PD_ROM int8_t *shift, int8_t *u) {
    for (int o = 0; o < rows; ++o) {
        int32_t t = (int32_t)(((int64_t)acc[o] * slope[o] + 16384) >> 15);
        u[o] = (int8_t)pd_sat(pd_rq(t, mult[o], shift[o]), -127, 127);
    }
    for (int o = rows; o < cols; ++o) u[o] = 0;
}

/* ---- float32 layers ---------------------------------------------------------------- */
static void pd_mv_f(PD_ROM float *W, PD_ROM float *bias, int rows, int cols,
                    const float *x, float *y) {
    for (int o = 0; o < rows; ++o) {
        float s = bias ? bias[o] : 0.0f;
        PD_ROM float *row = W + (int32_t)o * cols;
        for (int i = 0; i < cols; ++i) s = s + row[i] * x[i];
        y[o] = s;
    }
}

/* y = W^T x for W (rows x cols): the reverse pass */
static void pd_mvt_f(PD_ROM float *W, int rows, int cols, const float *x, float *y) {
    for (int i = 0; i < cols; ++i) y[i] = 0.0f;
    for (int o = 0; o < rows; ++o) {
        PD_ROM float *row = W + (int32_t)o * cols;
        for (int i = 0; i < cols; ++i) y[i] = y[i] + row[i] * x[o];
    }
}

static void pd_act_f(int softplus, const float *a, int rows, float *z, float *slope) {
    for (int o = 0; o < rows; ++o) {
        if (softplus) {
            z[o] = pd_softplus(a[o]);
            if (slope) slope[o] = pd_sigmoid(a[o]);
        } else {
            z[o] = pd_tanh(a[o]);
            if (slope) slope[o] = 1.0f - z[o] * z[o];
        }
    }
}

/* ---- the structured friction head (float32, both modes) ------------------------------
 * f[i] = -(fv qd + (fc + fa s + fs exp(-(qd ivs)^2)) s), s = tanh(qd ivc), on the virtual
 * speeds qd; c holds fv, fc, fa, fs, ivc, ivs (n each). accumulate: add to f. */
static void pd_friction_head(int n, const float *qd, PD_ROM float *c, int accumulate,
                             float *f) {
    for (int i = 0; i < n; ++i) {
        float s = pd_tanh(qd[i] * c[4 * n + i]);
        float x = qd[i] * c[5 * n + i];
        float dry = (c[n + i] + c[2 * n + i] * s) + c[3 * n + i] * pd_exp(-(x * x));
        float h = -((c[i] * qd[i]) + dry * s);
        f[i] = accumulate ? f[i] + h : h;
    }
}

/* ---- the Lagrangian assembly (float32, both modes) -----------------------------------
 * From the mass network's raw outputs `out` and their derivative along qd `dout`:
 * H qdd + H_dot qd into `inertia_hdq` and the reverse-pass seed `bar` (d T / d raw). */
static void pd_assemble(int n, const float *out, const float *dout, const float *qd,
                        const float *qdd, float shift, float epsilon, float *L, float *Ld,
                        float *sd, float *inertia_hdq, float *bar) {
    float v[PD_DOF], w[PD_DOF], u[PD_DOF];
    for (int i = 0; i < n * n; ++i) { L[i] = 0.0f; Ld[i] = 0.0f; }
    for (int i = 0; i < n; ++i) {
        float raw = out[i] + shift;
        L[i * n + i] = pd_softplus(raw) + epsilon;
        sd[i] = pd_sigmoid(raw);
        Ld[i * n + i] = sd[i] * dout[i];
    }
    int k = n;
    for (int r = 1; r < n; ++r)
        for (int c = 0; c < r; ++c, ++k) { L[r * n + c] = out[k]; Ld[r * n + c] = dout[k]; }
    for (int j = 0; j < n; ++j) {  /* L^T qd, L^T qdd, Ld^T qd */
        float sv = L[j * n + j] * qd[j], sw = L[j * n + j] * qdd[j], su = Ld[j * n + j] * qd[j];
        for (int i = j + 1; i < n; ++i) {
            sv = sv + L[i * n + j] * qd[i];
            sw = sw + L[i * n + j] * qdd[i];
            su = su + Ld[i * n + j] * qd[i];
        }
        v[j] = sv; w[j] = sw; u[j] = su;
    }
    for (int i = 0; i < n; ++i) {
        float si = L[i * n] * w[0], sa = Ld[i * n] * v[0], sb = L[i * n] * u[0];
        for (int j = 1; j <= i; ++j) {
            si = si + L[i * n + j] * w[j];
            sa = sa + Ld[i * n + j] * v[j];
            sb = sb + L[i * n + j] * u[j];
        }
        inertia_hdq[i] = si + (sa + sb);
        bar[i] = qd[i] * v[i] * sd[i];
    }
    k = n;
    for (int r = 1; r < n; ++r)
        for (int c = 0; c < r; ++c, ++k) bar[k] = qd[r] * v[c];
}

/* ---- the chain mass model (float32): Newton-Euler on a serial revolute chain ---------
 * models/_chain.py. pd_sincos: x = k pi/2 + r, |r| <= pi/4 (two-part pi/2), Taylor
 * polynomials to r^7 (sin) and r^8 (cos): about 1 ulp on |x| < 100 rad. */
static void pd_sincos(float x, float *s, float *c) {
    int32_t k = pd_round(x * 0.636619772f);
    float r = (x - (float)k * 1.57079637f) - (float)k * -4.37113883e-08f;
    float r2 = r * r;
    float sr = r + r * r2 * (-1.66666667e-01f + r2 * (8.33333333e-03f + r2 * (-1.98412698e-04f)));
    float cr = 1.0f + r2 * (-0.5f + r2 * (4.16666667e-02f + r2 * (-1.38888889e-03f
                                                                 + r2 * 2.48015873e-05f)));
    switch (k & 3) {
        case 0: *s = sr; *c = cr; break;
        case 1: *s = cr; *c = -sr; break;
        case 2: *s = -sr; *c = -cr; break;
        default: *s = -cr; *c = sr; break;
    }
}

static inline void pd_cross(const float *a, const float *b, float *out) {
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

/* y = R^T x (transpose: 1) or R x (0), R row-major 3 x 3. */
static inline void pd_rot3(const float *R, const float *x, int transpose, float *y) {
    for (int i = 0; i < 3; ++i)
        y[i] = transpose ? (R[i] * x[0] + R[3 + i] * x[1]) + R[6 + i] * x[2]
                         : (R[3 * i] * x[0] + R[3 * i + 1] * x[1]) + R[3 * i + 2] * x[2];
}

/* Per link PD_CHAIN_STRIDE constants: R0, R0 [a]x, R0 [a]x^2 (9 each, row-major), p (3),
 * axis a (3), mass, first moment m c (3), inertia about the origin (9), armature. */
#define PD_CHAIN_STRIDE 47
static float pd_crot[PD_DOF * 9], pd_cf[PD_DOF * 3], pd_cn[PD_DOF * 3];

/* tau = H(q) qdd + c(q, qd) + g(q) (N m) with base acceleration a0 (-gravity, or 0; in
 * flash like k); qd or qdd 0: taken as zeros. */
static void pd_rnea(int n, PD_ROM float *k, PD_ROM float *a0, const float *q,
                    const float *qd, const float *qdd, float *tau) {
    float w[3] = {0.0f, 0.0f, 0.0f}, wd[3] = {0.0f, 0.0f, 0.0f}, a[3];
    float t[3], u[3], v[3], x[3];
    for (int j = 0; j < 3; ++j) a[j] = a0[j];
    for (int i = 0; i < n; ++i) {
        PD_ROM float *c = k + i * PD_CHAIN_STRIDE;
        float *R = pd_crot + 9 * i;
        float s, co, p[3], ax[3], h[3], I[9];
        pd_sincos(q[i], &s, &co);
        for (int j = 0; j < 9; ++j) R[j] = (c[j] + s * c[9 + j]) + (1.0f - co) * c[18 + j];
        for (int j = 0; j < 3; ++j) { p[j] = c[27 + j]; ax[j] = c[30 + j]; h[j] = c[34 + j]; }
        for (int j = 0; j < 9; ++j) I[j] = c[37 + j];
        float vi = qd ? qd[i] : 0.0f, ai = qdd ? qdd[i] : 0.0f;
        /* the origin's acceleration, the angular velocity and acceleration, in link i */
        pd_cross(w, p, t); pd_cross(w, t, u); pd_cross(wd, p, t);
        for (int j = 0; j < 3; ++j) v[j] = (a[j] + t[j]) + u[j];
        pd_rot3(R, v, 1, a);
        pd_rot3(R, w, 1, v);            /* v: w of the parent, in link i */
        pd_rot3(R, wd, 1, x);
        pd_cross(v, ax, t);
        for (int j = 0; j < 3; ++j) {
            w[j] = v[j] + vi * ax[j];
            wd[j] = (x[j] + ai * ax[j]) + vi * t[j];
        }
        /* f = m a + wd x h + w x (w x h);  n = I wd + w x (I w) + h x a */
        float *f = pd_cf + 3 * i, *m = pd_cn + 3 * i;
        pd_cross(wd, h, t); pd_cross(w, h, u); pd_cross(w, u, v);
        for (int j = 0; j < 3; ++j) f[j] = (c[33] * a[j] + t[j]) + v[j];
        for (int j = 0; j < 3; ++j) {
            u[j] = (I[3 * j] * w[0] + I[3 * j + 1] * w[1]) + I[3 * j + 2] * w[2];
            x[j] = (I[3 * j] * wd[0] + I[3 * j + 1] * wd[1]) + I[3 * j + 2] * wd[2];
        }
        pd_cross(w, u, t); pd_cross(h, a, v);
        for (int j = 0; j < 3; ++j) m[j] = (x[j] + t[j]) + v[j];
    }
    for (int i = n - 1; i >= 0; --i) {
        PD_ROM float *c = k + i * PD_CHAIN_STRIDE;
        float *f = pd_cf + 3 * i, *m = pd_cn + 3 * i;
        if (i < n - 1) {  /* the child's wrench about this link's origin */
            PD_ROM float *cc = k + (i + 1) * PD_CHAIN_STRIDE;
            float p[3] = {cc[27], cc[28], cc[29]};
            pd_rot3(pd_crot + 9 * (i + 1), pd_cf + 3 * (i + 1), 0, t);
            pd_rot3(pd_crot + 9 * (i + 1), pd_cn + 3 * (i + 1), 0, u);
            pd_cross(p, t, v);
            for (int j = 0; j < 3; ++j) { m[j] = (m[j] + u[j]) + v[j]; f[j] = f[j] + t[j]; }
        }
        tau[i] = ((c[30] * m[0] + c[31] * m[1]) + c[32] * m[2])
                 + c[46] * (qdd ? qdd[i] : 0.0f);
    }
}

#endif /* PENNDYN_RT_H */
