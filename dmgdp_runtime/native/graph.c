/* A policy graph at batch 1 as a flat list of operations over one float arena (native_graph.py plans
 * it from the ONNX file), and one served action around it: the observation's checks, the OOD pair,
 * the action's clip and the OOD score's rules, in one call from Python. At batch 1 every tensor is a
 * short vector, so a graph runtime's per-node cost dominates what the arithmetic costs; here a node is
 * a loop.
 *
 * No -ffast-math: NaN must propagate (the runtime refuses a non-finite action, it never hides one),
 * and the matrix products keep their summation order.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

/* exp over a vector: glibc's libmvec AVX2 variant where there is one (NaN in, NaN out; within 4 ulp),
 * eight lanes a call; elsewhere expf. Without -ffast-math gcc never calls libmvec by itself. */
#if defined(__x86_64__) && defined(__AVX2__) && defined(__GLIBC__) && defined(DMGDP_LIBMVEC)
#include <immintrin.h>
extern __m256 _ZGVdN8v_expf(__m256);
static void exp_n(const float *a, float *out, int n) {
    int i = 0;
    for (; i + 8 <= n; i += 8) _mm256_storeu_ps(out + i, _ZGVdN8v_expf(_mm256_loadu_ps(a + i)));
    for (; i < n; ++i) out[i] = expf(a[i]);
}
#else
static void exp_n(const float *a, float *out, int n) {
    for (int i = 0; i < n; ++i) out[i] = expf(a[i]);
}
#endif

enum {
    OP_ADD = 1, OP_SUB, OP_MUL, OP_DIV, OP_MIN, OP_MAX,             /* out = a (op) b, strides 0 or 1 */
    OP_EXP = 10, OP_SIGMOID, OP_TANH, OP_RELU, OP_LEAKYRELU, OP_SOFTPLUS, OP_CLIP, OP_COPY, OP_NEG, OP_SQRT,
    OP_GEMV = 30, OP_GEMV16,                         /* out[m] = bias + a[n] W[n, m], W fp32 or fp16 */
    OP_RSUM = 40, OP_RSUMSQ, OP_RMAX, OP_RMIN,                        /* out[0] = reduce a[n] */
};

/* One operation: ints {code, out, a, b, c, n, m, sa, sb}, floats {alpha, beta}. */
#define OP_INTS 9
#define OP_FLOATS 2

static inline float fmin_nan(float a, float b) { return (a != a || a < b) ? a : b; }
static inline float fmax_nan(float a, float b) { return (a != a || a > b) ? a : b; }

/* Eight floats as one vector register (AVX here; the compiler picks the machine's width), loaded and
 * stored unaligned. */
typedef float v8 __attribute__((vector_size(32)));
static inline v8 load8(const float *p) { v8 v; __builtin_memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8 v) { __builtin_memcpy(p, &v, sizeof v); }

/* fp16 weights (IEEE binary16, read exactly as float): F16C's conversion where the CPU has it. They lie
 * in the float arena two to a word, so they are read through memcpy or F16C's loads (no aliasing). */
static inline float half_to_float(uint16_t h) {
    const uint32_t sign = (uint32_t)(h & 0x8000u) << 16, exp = (h >> 10) & 0x1fu;
    uint32_t man = h & 0x3ffu, bits;
    if (exp == 0x1f) bits = sign | 0x7f800000u | (man << 13);       /* inf, NaN */
    else if (exp) bits = sign | ((exp + 112u) << 23) | (man << 13);
    else if (!man) bits = sign;
    else {                                                           /* subnormal: man * 2^-24 */
        uint32_t e = 113;
        while (!(man & 0x400u)) { man <<= 1; --e; }
        bits = sign | (e << 23) | ((man & 0x3ffu) << 13);
    }
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}
#if defined(__F16C__)
#include <immintrin.h>
static inline v8 load8h(const uint16_t *p) { return (v8)_mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)p)); }
#else
static inline v8 load8h(const uint16_t *p) {
    uint16_t h[8];
    memcpy(h, p, sizeof h);
    v8 v;
    for (int i = 0; i < 8; ++i) v[i] = half_to_float(h[i]);
    return v;
}
#endif

/* Weight i of a product's W, stored as fp32 or fp16 (half: a constant, so each caller gets its own copy). */
static inline __attribute__((always_inline)) v8 wload8(const void *w, size_t i, int half) {
    return half ? load8h((const uint16_t *)w + i) : load8((const float *)w + i);
}
static inline __attribute__((always_inline)) float wload1(const void *w, size_t i, int half) {
    if (!half) return ((const float *)w)[i];
    uint16_t h;
    memcpy(&h, (const uint16_t *)w + i, sizeof h);
    return half_to_float(h);
}

static inline __attribute__((always_inline)) void gemv_any(const float *restrict x, const void *restrict w,
                                                          const float *restrict bias, float *restrict out,
                                                          int n, int m, int half) {
    /* W as the planner lays it out (native_graph.blocked): each run of 64 columns, then one run of the
     * whole eights left (at most 56 columns), then the last few, each run stored row after row, so that
     * every block streams through memory in order. A run's outputs sit in up to eight accumulators of
     * eight (enough independent FMAs to hide their latency: one accumulator per run of 8 would wait on
     * each FMA in turn). */
    int j0 = 0;
    size_t at = 0;  /* W's element where the current run starts */
    for (; j0 + 64 <= m; j0 += 64, at += (size_t)n * 64) {
        v8 acc[8];
        for (int r = 0; r < 8; ++r) acc[r] = bias ? load8(bias + j0 + 8 * r) : (v8){0};
        for (int i = 0; i < n; ++i) {
            const v8 xi = (v8){0} + x[i];
            for (int r = 0; r < 8; ++r) acc[r] += xi * wload8(w, at + (size_t)i * 64 + 8 * r, half);
        }
        for (int r = 0; r < 8; ++r) store8(out + j0 + 8 * r, acc[r]);
    }
    const int nv = (m - j0) / 8;  /* < 8 */
    if (nv > 0) {
        v8 acc[8];
        for (int r = 0; r < nv; ++r) acc[r] = bias ? load8(bias + j0 + 8 * r) : (v8){0};
        for (int i = 0; i < n; ++i) {
            const v8 xi = (v8){0} + x[i];
            for (int r = 0; r < nv; ++r) acc[r] += xi * wload8(w, at + (size_t)i * 8 * nv + 8 * r, half);
        }
        for (int r = 0; r < nv; ++r) store8(out + j0 + 8 * r, acc[r]);
        j0 += 8 * nv;
        at += (size_t)n * 8 * nv;
    }
    const int rest = m - j0;  /* < 8 */
    if (rest > 0) {
        float acc[8];
        for (int j = 0; j < rest; ++j) acc[j] = bias ? bias[j0 + j] : 0.0f;
        for (int i = 0; i < n; ++i)
            for (int j = 0; j < rest; ++j) acc[j] += x[i] * wload1(w, at + (size_t)i * rest + j, half);
        for (int j = 0; j < rest; ++j) out[j0 + j] = acc[j];
    }
}

static void gemv(const float *x, const float *w, const float *bias, float *out, int n, int m) {
    gemv_any(x, w, bias, out, n, m, 0);
}
static void gemv16(const float *x, const uint16_t *w, const float *bias, float *out, int n, int m) {
    gemv_any(x, w, bias, out, n, m, 1);
}

void run_plan(float *arena, const int *ops, const float *params, int n_ops) {
    for (int k = 0; k < n_ops; ++k) {
        const int *o = ops + k * OP_INTS;
        const float alpha = params[k * OP_FLOATS], beta = params[k * OP_FLOATS + 1];
        float *out = arena + o[1];
        const float *a = arena + o[2], *b = arena + o[3];
        const int n = o[5], sa = o[7], sb = o[8];
        switch (o[0]) {
        case OP_ADD: for (int i = 0; i < n; ++i) out[i] = a[i * sa] + b[i * sb]; break;
        case OP_SUB: for (int i = 0; i < n; ++i) out[i] = a[i * sa] - b[i * sb]; break;
        case OP_MUL: for (int i = 0; i < n; ++i) out[i] = a[i * sa] * b[i * sb]; break;
        case OP_DIV: for (int i = 0; i < n; ++i) out[i] = a[i * sa] / b[i * sb]; break;
        case OP_MIN: for (int i = 0; i < n; ++i) out[i] = fmin_nan(a[i * sa], b[i * sb]); break;
        case OP_MAX: for (int i = 0; i < n; ++i) out[i] = fmax_nan(a[i * sa], b[i * sb]); break;
        case OP_EXP: exp_n(a, out, n); break;
        case OP_SIGMOID: for (int i = 0; i < n; ++i) out[i] = 1.0f / (1.0f + expf(-a[i])); break;
        case OP_TANH: for (int i = 0; i < n; ++i) out[i] = tanhf(a[i]); break;
        case OP_RELU: for (int i = 0; i < n; ++i) out[i] = a[i] < 0.0f ? 0.0f : a[i]; break;
        case OP_LEAKYRELU: for (int i = 0; i < n; ++i) out[i] = a[i] < 0.0f ? alpha * a[i] : a[i]; break;
        case OP_SOFTPLUS: for (int i = 0; i < n; ++i) out[i] = a[i] > 20.0f ? a[i] : log1pf(expf(a[i])); break;
        case OP_CLIP: for (int i = 0; i < n; ++i) out[i] = a[i] < alpha ? alpha : (a[i] > beta ? beta : a[i]); break;
        case OP_COPY: for (int i = 0; i < n; ++i) out[i] = a[i]; break;
        case OP_NEG: for (int i = 0; i < n; ++i) out[i] = -a[i]; break;
        case OP_SQRT: for (int i = 0; i < n; ++i) out[i] = sqrtf(a[i]); break;  /* NaN below 0, as ONNX's */
        case OP_GEMV: gemv(a, b, o[4] >= 0 ? arena + o[4] : NULL, out, n, o[6]); break;
        case OP_GEMV16: gemv16(a, (const uint16_t *)b, o[4] >= 0 ? arena + o[4] : NULL, out, n, o[6]); break;
        case OP_RSUM: { float s = 0.0f; for (int i = 0; i < n; ++i) s += a[i]; out[0] = s; } break;
        case OP_RSUMSQ: { float s = 0.0f; for (int i = 0; i < n; ++i) s += a[i] * a[i]; out[0] = s; } break;
        case OP_RMAX: { float s = a[0]; for (int i = 1; i < n; ++i) s = fmax_nan(s, a[i]); out[0] = s; } break;
        case OP_RMIN: { float s = a[0]; for (int i = 1; i < n; ++i) s = fmin_nan(s, a[i]); out[0] = s; } break;
        default: break;  /* the planner emits no other code */
        }
    }
}

/* Where serve_row finds its operands in the arena (offsets, in floats). */
enum { IO_OBS, IO_NOISE, IO_PREV_OBS, IO_PREV_ACT, IO_ACTION, IO_Q, IO_OOD, IO_OBS_LOW, IO_OBS_HIGH,
       IO_ACT_LOW, IO_ACT_HIGH, IO_ACT_MID, IO_OBS_DIM, IO_ACT_DIM, IO_HAS_BOUNDS, IO_COUNT };
enum { OOB_REJECT = 0, OOB_CLIP = 1, OOB_ALLOW = 2 };
enum { SERVED = 0, NON_FINITE = 1, OUT_OF_BOUNDS = 2, SERVED_NON_FINITE_ACTION = 3, OUTSIDE_BIT = 4 };

/* The observation at IO_OBS checked as the runtime checks it: NON_FINITE, or OUT_OF_BOUNDS with
 * "reject"; else SERVED, plus OUTSIDE_BIT when it lies outside the bounds (clipped in place with "clip"). */
int check_row(float *arena, const int *io, int oob) {
    float *obs = arena + io[IO_OBS];
    const int od = io[IO_OBS_DIM];
    for (int i = 0; i < od; ++i)
        if (!isfinite(obs[i])) return NON_FINITE;
    if (!io[IO_HAS_BOUNDS]) return SERVED;
    const float *low = arena + io[IO_OBS_LOW], *high = arena + io[IO_OBS_HIGH];
    int inside = 1;
    for (int i = 0; i < od; ++i)
        if (obs[i] < low[i] || obs[i] > high[i]) inside = 0;
    if (inside) return SERVED;
    if (oob == OOB_REJECT) return OUT_OF_BOUNDS;
    if (oob == OOB_CLIP)
        for (int i = 0; i < od; ++i) obs[i] = obs[i] < low[i] ? low[i] : (obs[i] > high[i] ? high[i] : obs[i]);
    return SERVED | OUTSIDE_BIT;
}

/* One served action on a checked observation: the caller has written the noise at IO_NOISE and, with
 * have_prev, the previous pair at IO_PREV_OBS / IO_PREV_ACT (without, the observation itself and the
 * middle action). The action is clipped to its bounds (NaN stays NaN), and the OOD score is 0 when it is
 * not finite or the observation lay outside the bounds. SERVED (the observation and the action are then
 * the previous pair in place for the next call), or SERVED_NON_FINITE_ACTION. */
int serve_row(float *arena, const int *ops, const float *params, int n_ops, const int *io, int inside, int have_prev) {
    const int od = io[IO_OBS_DIM], ad = io[IO_ACT_DIM];
    if (!have_prev) {
        const float *obs = arena + io[IO_OBS], *mid = arena + io[IO_ACT_MID];
        float *prev_obs = arena + io[IO_PREV_OBS], *prev_act = arena + io[IO_PREV_ACT];
        for (int i = 0; i < od; ++i) prev_obs[i] = obs[i];
        for (int i = 0; i < ad; ++i) prev_act[i] = mid[i];
    }
    run_plan(arena, ops, params, n_ops);
    float *action = arena + io[IO_ACTION], *ood = arena + io[IO_OOD];
    const float *alow = arena + io[IO_ACT_LOW], *ahigh = arena + io[IO_ACT_HIGH];
    int finite = 1;
    for (int i = 0; i < ad; ++i) {
        float a = action[i];
        a = a < alow[i] ? alow[i] : (a > ahigh[i] ? ahigh[i] : a);
        action[i] = a;
        if (!isfinite(a)) finite = 0;
    }
    if (!isfinite(ood[0]) || !inside) ood[0] = 0.0f;
    if (!finite) return SERVED_NON_FINITE_ACTION;
    /* the next action's previous pair, in place (the caller then passes have_prev without copying) */
    const float *obs = arena + io[IO_OBS];
    float *prev_obs = arena + io[IO_PREV_OBS], *prev_act = arena + io[IO_PREV_ACT];
    for (int i = 0; i < od; ++i) prev_obs[i] = obs[i];
    for (int i = 0; i < ad; ++i) prev_act[i] = action[i];
    return SERVED;
}
