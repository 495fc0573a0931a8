/* The fracjoint closed loop in C: reference, controller, RK4 plant, divergence check.
 *
 * One sample k: the controller reads the plant state x_k and the reference q_d(t_k) and
 * gives the voltage u_k (zero-order hold); one RK4 step of length dt gives x_{k+1}.
 * Output row k (FJ_NCOLS reals): x_k (5n), u_k, e_k, i_d,k, i_e,k, v_k (n each).
 * A run stops early when the state turns non-finite or exceeds FJ_DIVERGENCE_LIMIT.
 * No heap: the caller provides the workspace (fj_workspace_size reals) and the output.
 */
#ifndef FJ_CLOSED_LOOP_H
#define FJ_CLOSED_LOOP_H

#include <stddef.h>

#include "fj_config.h"
#include "fj_operator.h"

#define FJ_NCOLS (10 * FJ_N)
#define FJ_DIVERGENCE_LIMIT 1e6

typedef struct {
    long steps;             /* RK4 steps; samples are steps + 1 */
    fj_real dt;             /* controller sample = RK4 step (s) */
    const fj_real *p;       /* plant parameters (FJ_NP) */
    const fj_real *k;       /* controller parameters (FJ_NK) */
    const fj_real *x0;      /* initial state (FJ_NX) */
    const fj_real *q_ref;   /* reference, (steps+1) x FJ_N row-major, or NULL: the circle */
    fj_real traj[5];        /* circle: cx, cy, radius, period, elbow (+1 / -1) */
    fj_real z0[FJ_NZ];      /* reference solver seed (n != 2: [q, 0, 0, q_rest]) */
    fj_operator outer;      /* D^-lambda1 on e */
    fj_operator inner;      /* D^-lambda2 on i_e */
    int accel_filtered;     /* 0: measured theta'', 1: filtered derivative of theta' */
} fj_problem;

/* Reals of workspace fj_run needs for this problem. */
long fj_workspace_size(const fj_problem *pb);

/* Run the closed loop. Writes at most steps+1 rows to `out`; returns the number of rows
 * written and sets *diverged. Returns -1 if a generated function reports an error. */
long fj_run(const fj_problem *pb, fj_real *work, fj_real *out, int *diverged);

#endif
