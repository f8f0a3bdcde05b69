/* Batched float32 products with 64 output columns, a hidden layer's, for fwvpo_utils/kernels.py (compiled at
   first use; see compiled_bmm64 there): C[i] = bias[i] + A[i] @ B[i] for i < batch, C [M, 64] contiguous,
   A [M, K] at any strides (x, or x^T for a weight's gradient), B [K, 64] with its rows contiguous, bias a
   row of 64 or none (zeros).

   A block of R rows of C stays in registers (6 x 64 floats: 24 of AVX-512's 32 vector registers, spilled
   on AVX2) while k runs over A's columns, each step one fused multiply-add (fmaf) per output, in k's order,
   and no other contraction (-ffp-contract=off): the vector width cannot move a float. Over a long k (a weight's
   gradient sums over the batch's rows) the registers sum CHUNK steps at a time, each chunk then added to C,
   so that the rounding error grows as MKL's blocked sums' does rather than with k. No packing: a row of B is
   four vectors as it lies. */

#include <math.h>

#define COLUMNS 64
#define R 6
#define CHUNK 128

/* acc += A[:rows, k0:k1] @ B[k0:k1] */
static inline __attribute__((always_inline)) void add_product(
    const int rows, long k0, long k1, const float *a, long a_row, long a_col, const float *b, long b_row,
    float acc[R][COLUMNS]) {
    for (long k = k0; k < k1; k++) {
        const float *b_k = b + k * b_row;
        for (int r = 0; r < rows; r++) {
            const float a_rk = a[r * a_row + k * a_col];
            for (int n = 0; n < COLUMNS; n++) acc[r][n] = fmaf(a_rk, b_k[n], acc[r][n]);
        }
    }
}

/* One chunk k0..k1 of R (or fewer) rows of C: C = bias + the chunk's sum for the first, C += it for the others. */
static inline __attribute__((always_inline)) void block(
    const int rows, long k0, long k1, const float *a, long a_row, long a_col, const float *b, long b_row,
    const float *bias, float *c) {
    float acc[R][COLUMNS];
    for (int r = 0; r < rows; r++)
        for (int n = 0; n < COLUMNS; n++) acc[r][n] = 0.0f;
    add_product(rows, k0, k1, a, a_row, a_col, b, b_row, acc);
    const float *base = k0 == 0 ? bias : c;
    for (int r = 0; r < rows; r++)
        for (int n = 0; n < COLUMNS; n++)
            c[r * COLUMNS + n] = base ? base[(k0 == 0 ? 0 : r * COLUMNS) + n] + acc[r][n] : acc[r][n];
}

void bmm64(long batch, long m_size, long k_size, const float *a, long a_batch, long a_row, long a_col,
           const float *b, long b_batch, long b_row, const float *bias, long bias_batch, float *c) {
    for (long i = 0; i < batch; i++) {
        const float *a_i = a + i * a_batch, *b_i = b + i * b_batch, *bias_i = bias ? bias + i * bias_batch : 0;
        float *c_i = c + i * m_size * COLUMNS;
        /* chunks of k outermost: a chunk of B's rows stays in cache while every block of C's rows reads it (a
           weight's gradient over 10,240 rows re-read all of B for each block otherwise) */
        for (long k0 = 0; k0 < k_size || k0 == 0; k0 += CHUNK) {
            const long k1 = k0 + CHUNK < k_size ? k0 + CHUNK : k_size;
            long m = 0;
            for (; m + R <= m_size; m += R)
                block(R, k0, k1, a_i + m * a_row, a_row, a_col, b_i, b_row, bias_i, c_i + m * COLUMNS);
            const int rest = (int)(m_size - m); /* one call a size, so that each is unrolled as R's is */
            const float *a_m = a_i + m * a_row;
            float *c_m = c_i + m * COLUMNS;
            if (rest == 1) block(1, k0, k1, a_m, a_row, a_col, b_i, b_row, bias_i, c_m);
            if (rest == 2) block(2, k0, k1, a_m, a_row, a_col, b_i, b_row, bias_i, c_m);
            if (rest == 3) block(3, k0, k1, a_m, a_row, a_col, b_i, b_row, bias_i, c_m);
            if (rest == 4) block(4, k0, k1, a_m, a_row, a_col, b_i, b_row, bias_i, c_m);
            if (rest == 5) block(5, k0, k1, a_m, a_row, a_col, b_i, b_row, bias_i, c_m);
        }
    }
}
