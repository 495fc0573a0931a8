/* The fracjoint controller step for a microcontroller (fracjoint embed).
 *
 * One sample: the operators' history, the generated controller (fj_controller_exact or
 * fj_controller_filtered), then the operators take e and i_e. Pure and reentrant: the
 * caller owns the state; no heap, no libc, no static mutable data. fje_params.h (written
 * by `fracjoint embed` for a scenario) holds the operators, gains and sample step as
 * constants, and the memory sizes FJE_MEM1 and FJE_MEM2.
 *
 * Input of a sample (FJE_NIN reals): the plant state y = [q, q', theta, theta', i]
 * (FJ_NX), the measured motor acceleration theta'' (FJ_N; unused when filtered) and the
 * reference q_d (FJ_N). Output (FJE_NOUT reals): u, e, i_d, i_e, v (FJ_N each).
 */
#ifndef FJE_H
#define FJE_H

#include "fj_operator.h"
#include "fje_params.h"

#define FJE_NIN (FJ_NX + 2 * FJ_N)
#define FJE_NOUT (5 * FJ_N)

typedef struct {
    fj_real mem1[FJE_MEM1];  /* D^-lambda1 on e */
    fj_real mem2[FJE_MEM2];  /* D^-lambda2 on i_e */
    fj_real filt[FJ_N];      /* derivative filter of theta' */
    long head1, head2;
} fje_state;

/* Zero operator history; the derivative filter starts at theta' of y0 (FJ_NX reals). */
void fje_init(fje_state *s, const fj_real *y0);

/* One controller sample; returns 0, or the generated function's error code. */
int fje_step(fje_state *s, const fj_real *in, fj_real *out);

#endif
