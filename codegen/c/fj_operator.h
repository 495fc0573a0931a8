/* Sampled fractional operators D^alpha for the fracjoint C harness.
 *
 * Every operator is linear: y_k = gain * u_k + history(memory), then the memory takes u_k.
 * Four kinds (fj_operator in fj_config.h) cover every method of fracjoint.derive.operators:
 *   FJ_GL       Grunwald-Letnikov on a window: coefficients c_0..c_{L-1}; memory is a ring
 *               buffer of the last L-1 inputs per channel (gl-short).
 *   FJ_FILTER   a sampled linear filter in modal form, x_i <- x_i + (delta_i x_i + b_i u),
 *               y = c . x + d u (Oustaloup, refined Oustaloup, Matsuda, and the exact
 *               integrator of the integer controller), O(rows) per sample; coefficients
 *               are delta (rows), b (rows), c (rows), d; memory is one state vector per
 *               channel.
 *   FJ_GL_FULL  Grunwald-Letnikov, full memory (gl): coefficients c_0..c_{N-1} for a run of
 *               N = rows + 1 samples; the history is the exact full sum by block convolution
 *               (Hairer, Lubich & Schlichte 1985): squares of doubling size S >= B (B = terms,
 *               a power of two) of the lower-triangular Toeplitz matrix, each by one FFT of
 *               length 2S when its last input arrives, and triangles of side B near the
 *               diagonal summed directly. O(log^2 N) per sample; the memory holds the inputs,
 *               the future history terms, the spectra of every level, twiddles and scratch.
 *   FJ_GL_SOE   fixed-memory full history (gl-soe): W = rows + 1 exact weights on a ring
 *               buffer and M = terms exponentials for the tail; coefficients c_0..c_{W-1},
 *               rates r_1..r_M, gains b_1..b_M; memory per channel the ring, then the states.
 * `head` is the ring position (FJ_GL, FJ_GL_SOE) or the number of samples taken (FJ_GL_FULL).
 * No allocation: the caller passes all memory (fj_operator_memory_size reals).
 * Compiling with -DFJ_KINDS=mask (bit 1 << kind per kind kept) leaves the other kinds out.
 */
#ifndef FJ_OPERATOR_H
#define FJ_OPERATOR_H

#include "fj_config.h"

/* Reals of memory an operator needs for `channels` signals (scratch included). */
long fj_operator_memory_size(const fj_operator *op, int channels);

/* Zero history (FJ_GL_FULL also computes its twiddles and spectra here). */
void fj_operator_reset(const fj_operator *op, fj_real *mem, long *head, int channels);

/* The weight of the current sample. */
fj_real fj_operator_gain(const fj_operator *op);

/* What the memory contributes to the output, one value per channel. */
void fj_operator_history(const fj_operator *op, const fj_real *mem, long head, int channels,
                         fj_real *hist);

/* Take the current inputs u (one per channel) into the memory. */
void fj_operator_update(const fj_operator *op, fj_real *mem, long *head, int channels,
                        const fj_real *u);

#endif
