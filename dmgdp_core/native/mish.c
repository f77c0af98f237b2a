/* Mish and its derivative, one pass over memory each, vectorised by the compiler (libmvec expf).
 *
 * forward:  e = exp(min(x, 20)), n = e (e + 2), tanh(softplus(x)) = n / (n + 2), y = x * n / (n + 2)
 * backward: e again (recomputed from x: an exp is cheaper than writing and reading a saved array),
 *           sigmoid(x) = e / (1 + e), dy/dx = tanh(softplus(x)) + x sigmoid(x) (1 - tanh(softplus(x))^2)
 * For x > 20, tanh(softplus(x)) and sigmoid(x) are 1.0 in float32, which the clamp keeps exact.
 */
#include <math.h>
#include <stddef.h>

void mish_forward(const float *restrict x, float *restrict y, size_t n) {
    for (size_t i = 0; i < n; ++i) {
        float e = expf(fminf(x[i], 20.0f));
        float m = e * (e + 2.0f);
        y[i] = x[i] * (m / (m + 2.0f));
    }
}

void mish_backward(const float *restrict x, const float *restrict grad, float *restrict out, size_t n) {
    for (size_t i = 0; i < n; ++i) {
        float e = expf(fminf(x[i], 20.0f));
        float m = e * (e + 2.0f);
        float t = m / (m + 2.0f);
        float s = e / (1.0f + e);
        out[i] = grad[i] * (t + x[i] * s * (1.0f - t * t));
    }
}

/* bfloat16 in and out (autocast's dtype for the matmuls before and after each Mish). A bfloat16
 * has 65536 values, so mish(x) and mish'(x) are two tables indexed by x's bits, filled once by
 * mish_bf16_init with the float formulas above: one gather per element instead of an exp and two
 * divisions, and the same values the float kernel would give before rounding to bfloat16. */
#include <stdint.h>
#include <string.h>

static uint16_t mish_bf16_table[65536];
static float mish_slope_bf16_table[65536];

static inline float bf16_to_float(uint16_t h) {
    uint32_t bits = (uint32_t)h << 16;
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

static inline uint16_t float_to_bf16(float f) {  /* round to nearest even; NaN stays NaN */
    uint32_t bits;
    memcpy(&bits, &f, sizeof bits);
    if ((bits & 0x7fffffffu) > 0x7f800000u)
        return (uint16_t)((bits >> 16) | 0x0040u);
    return (uint16_t)((bits + 0x7fffu + ((bits >> 16) & 1u)) >> 16);
}

void mish_bf16_init(void) {
    for (uint32_t h = 0; h < 65536; ++h) {
        float x = bf16_to_float((uint16_t)h), y, slope, one = 1.0f;
        mish_forward(&x, &y, 1);
        mish_backward(&x, &one, &slope, 1);
        mish_bf16_table[h] = float_to_bf16(y);
        mish_slope_bf16_table[h] = slope;
    }
}

void mish_forward_bf16(const uint16_t *restrict x, uint16_t *restrict y, size_t n) {
    for (size_t i = 0; i < n; ++i)
        y[i] = mish_bf16_table[x[i]];
}

void mish_backward_bf16(const uint16_t *restrict x, const uint16_t *restrict grad, uint16_t *restrict out,
                        size_t n) {
    for (size_t i = 0; i < n; ++i)
        out[i] = float_to_bf16(bf16_to_float(grad[i]) * mish_slope_bf16_table[x[i]]);
}
