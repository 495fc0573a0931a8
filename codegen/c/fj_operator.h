/* Sampled fractional operators D^alpha for the fracjoint C harness.
 *
 * Every operator is linear: y_k = gain * u_k + history(memory), then the memory takes u_k.
 * Two kinds (fj_operator in fj_config.h) cover every method of fracjoint.derive.operators:
 *   FJ_GL      Grunwald-Letnikov: coefficients c_0..c_{L-1}; memory is a ring buffer of
 *              the last L-1 inputs per channel (full memory: L = number of samples).
 *   FJ_FILTER  a sampled linear filter x+ = A x + B u, y = C x + D u (Oustaloup, refined
 *              Oustaloup, Matsuda, and the exact integrator of the integer controller);
 *              coefficients are A (row-major), B, C, D; memory is one state vector per
 *              channel.
 * No allocation: the caller passes all memory (fj_operator_memory_size reals).
 */
#ifndef FJ_OPERATOR_H
#define FJ_OPERATOR_H

#include "fj_config.h"

/* Reals of memory an operator needs for `channels` signals (scratch included). */
long fj_operator_memory_size(const fj_operator *op, int channels);

/* Zero history. `head` is the ring-buffer position (GL only). */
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
