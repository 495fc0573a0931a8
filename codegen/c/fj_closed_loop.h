/* The fracjoint closed loop in C: reference, controller, RK4 plant, divergence check.
 *
 * One sample k: the controller reads the plant state x_k and the reference q_d(t_k) and
 * gives the voltage u_k (zero-order hold); one RK4 step of length dt gives x_{k+1}.
 * Output row (FJ_NCOLS reals, columns FJ_COL_* of fj_config.h): x_k, u_k, e_k, i_d,k,
 * i_e,k, v_k, for every record_every-th sample and the last one. The problem struct
 * fj_problem is generated into fj_config.h.
 * A run stops early when the state turns non-finite or exceeds FJ_DIVERGENCE_LIMIT.
 * The metrics (docs/design.md) are folded in at every sample, whatever is recorded.
 * A run can go in pieces: fj_begin, then fj_advance as often as needed (the reference
 * table, if any, may be handed over piece by piece: q_ref from sample ref_first).
 * No heap: the caller provides the state (fj_state_size bytes), the workspace
 * (fj_workspace_size reals) and the output.
 */
#ifndef FJ_CLOSED_LOOP_H
#define FJ_CLOSED_LOOP_H

#include <stddef.h>

#include "fj_config.h"
#include "fj_operator.h"

#define FJ_DIVERGENCE_LIMIT 1e6

/* Metrics of fj_metrics, in this order. */
#define FJ_NMETRICS 9
#define FJ_METRIC_NAMES "samples", "e2_sum", "e_max", "e_final", "task_max", "u_max", \
                        "ie_max", "diverged", "finished"

/* Where a run stands between calls (opaque to callers). */
typedef struct {
    long k;                     /* next sample */
    long head1, head2;          /* operator positions */
    int finished, diverged;
    fj_real x[FJ_NX], z[FJ_NZ], q_prev[FJ_N], filt[FJ_N];
    double e2_sum, e_max, e_final, task_max, u_max, ie_max;  /* over samples 0..k-1 */
} fj_state;

/* Bytes of fj_state. */
long fj_state_size(void);

/* Reals of workspace a run of this problem needs. */
long fj_workspace_size(const fj_problem *pb);

/* Output rows a whole run can write: steps / record_every + 2. */
long fj_max_rows(const fj_problem *pb);

/* Start a run: initial state, zero operator history. */
void fj_begin(const fj_problem *pb, fj_state *st, fj_real *work);

/* Run up to `samples` more samples (fewer at the end or at divergence). Writes the recorded
 * rows to `out` (and their tip positions FK(q), two reals each, to `tips` unless NULL) and
 * returns how many, or -1 if a generated function reports an error. */
long fj_advance(const fj_problem *pb, fj_state *st, fj_real *work, long samples,
                fj_real *out, fj_real *tips);

/* The metrics so far, FJ_NMETRICS values (FJ_METRIC_NAMES). */
void fj_metrics(const fj_state *st, double *m);

/* A whole run: writes at most fj_max_rows rows to `out`; returns the number written and
 * sets *diverged, or returns -1 if a generated function reports an error. */
long fj_run(const fj_problem *pb, fj_real *work, fj_real *out, int *diverged);

/* The ABI as compiled: fills offsets[] with offsetof of each member (in the order of
 * FJ_PROBLEM_FIELDS / FJ_OPERATOR_FIELDS) and returns sizeof the struct. */
long fj_abi_problem(long *offsets);
long fj_abi_operator(long *offsets);

#endif
