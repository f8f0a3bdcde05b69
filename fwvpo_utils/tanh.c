/* tanh over a float32 array, for fwvpo_utils/kernels.py (compiled at first use; see compiled_tanh there).

   tanh(x) ~ p(x) / q(x), the 13/6-degree rational interpolant on [-9, 9] of Eigen's fast float tanh
   (generic_fast_tanh_float, after Gonnet and Guennebaud): p odd, q even, in x^2 by Horner's rule. Beyond
   +-7.905 the clamp holds p/q at +-1 (tanh is within 3e-7 of it there); below 4e-4 in magnitude tanh(x) rounds to x.
   Every step is one IEEE operation (built with -ffp-contract=off: no fused multiply-adds), so the result
   is the same on every CPU, vectorised or not; the branches are selects, which -fno-trapping-math lets
   the compiler vectorise. NaN stays NaN. */

void tanh_f32(const float *restrict x, float *restrict y, long long n) {
    for (long long i = 0; i < n; i++) {
        float v = x[i];
        float c = v < -7.90531110763549805f ? -7.90531110763549805f : v;
        c = c > 7.90531110763549805f ? 7.90531110763549805f : c;
        float c2 = c * c;
        float p = -2.76076847742355e-16f;
        p = p * c2 + 2.00018790482477e-13f;
        p = p * c2 - 8.60467152213735e-11f;
        p = p * c2 + 5.12229709037114e-08f;
        p = p * c2 + 1.48572235717979e-05f;
        p = p * c2 + 6.37261928875436e-04f;
        p = p * c2 + 4.89352455891786e-03f;
        p = p * c;
        float q = 1.19825839466702e-06f;
        q = q * c2 + 1.18534705686654e-04f;
        q = q * c2 + 2.26843463243900e-03f;
        q = q * c2 + 4.89352518554385e-03f;
        float a = v < 0.0f ? -v : v;
        y[i] = a < 4e-4f ? v : p / q;
    }
}
