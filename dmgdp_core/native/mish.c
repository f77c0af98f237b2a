/* Mish and its derivative, one pass over memory each, vectorised by the compiler (libmvec expf).
 *
 * forward:  e = exp(min(x, 20)), n = e (e + 2), tanh(softplus(x)) = n / (n + 2), y = x * n / (n + 2)
 * backward: with the saved e: sigmoid(x) = e / (1 + e),
 *           dy/dx = tanh(softplus(x)) + x sigmoid(x) (1 - tanh(softplus(x))^2)
 * For x > 20, tanh(softplus(x)) and sigmoid(x) are 1.0 in float32, which the clamp keeps exact.
 */
#include <math.h>
#include <stddef.h>

void mish_forward(const float *restrict x, float *restrict y, float *restrict e_out, size_t n) {
    for (size_t i = 0; i < n; ++i) {
        float e = expf(fminf(x[i], 20.0f));
        float m = e * (e + 2.0f);
        e_out[i] = e;
        y[i] = x[i] * (m / (m + 2.0f));
    }
}

void mish_backward(const float *restrict x, const float *restrict e_in, const float *restrict grad,
                   float *restrict out, size_t n) {
    for (size_t i = 0; i < n; ++i) {
        float e = e_in[i];
        float m = e * (e + 2.0f);
        float t = m / (m + 2.0f);
        float s = e / (1.0f + e);
        out[i] = grad[i] * (t + x[i] * s * (1.0f - t * t));
    }
}
