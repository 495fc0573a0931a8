/* The controller step built for the host (fracjoint embed's reference): the same sources
 * as the firmware, compiled by the host's compiler in the same precision, with the
 * firmware's loop over a tape and the state size for callers that keep the state. */
#include "fje.h"

long fje_state_bytes(void);
long fje_run_tape(fje_state *s, long n, const fj_real *in, fj_real *out);

long fje_state_bytes(void)
{
    return (long)sizeof(fje_state);
}

/* The firmware's main loop (fje_firmware.c) on arrays, in the caller's state (fje_state_bytes
 * bytes): returns the samples done. */
long fje_run_tape(fje_state *s, long n, const fj_real *in, fj_real *out)
{
    long k;
    fje_init(s, in);
    for (k = 0; k < n; ++k) {
        if (fje_step(s, in + k * FJE_NIN, out + k * FJE_NOUT)) break;
    }
    return k;
}
