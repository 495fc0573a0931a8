/* The controller step for a microcontroller: see fje.h. */
#include "fje.h"

#include "fj_controller.h"

void fje_init(fje_state *s, const fj_real *y0)
{
    int j;
    fj_operator_reset(&fje_outer, s->mem1, &s->head1, FJ_N);
    fj_operator_reset(&fje_inner, s->mem2, &s->head2, FJ_N);
    for (j = 0; j < FJ_N; ++j) s->filt[j] = y0[3 * FJ_N + j];
}

int fje_step(fje_state *s, const fj_real *in, fj_real *out)
{
    const fj_real *arg[10];
    fj_real *res[6];
    fj_real hist1[FJ_N], hist2[FJ_N], filt_next[FJ_N];
    fj_real gain1 = fj_operator_gain(&fje_outer), gain2 = fj_operator_gain(&fje_inner);
    fj_real dt = FJE_DT;
    casadi_int iw[1];
    fj_real w[1];
    int j, rc;

    fj_operator_history(&fje_outer, s->mem1, s->head1, FJ_N, hist1);
    fj_operator_history(&fje_inner, s->mem2, s->head2, FJ_N, hist2);
    arg[0] = in; arg[1] = in + FJ_NX; arg[2] = in + FJ_NX + FJ_N; arg[3] = hist1;
    arg[4] = hist2; arg[5] = &gain1; arg[6] = &gain2; arg[7] = s->filt; arg[8] = fje_k;
    arg[9] = &dt;
    res[0] = out; res[1] = out + FJ_N; res[2] = out + 2 * FJ_N; res[3] = out + 3 * FJ_N;
    res[4] = out + 4 * FJ_N; res[5] = filt_next;
    rc = FJE_CONTROLLER(arg, res, iw, w, 0);
    if (rc) return rc;
    fj_operator_update(&fje_outer, s->mem1, &s->head1, FJ_N, out + FJ_N);
    fj_operator_update(&fje_inner, s->mem2, &s->head2, FJ_N, out + 3 * FJ_N);
    for (j = 0; j < FJ_N; ++j) s->filt[j] = filt_next[j];
    return 0;
}
