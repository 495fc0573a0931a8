/* The fracjoint closed loop in C: reference, controller, RK4 plant, divergence check.
 *
 * One sample k: the controller reads the plant state x_k and the reference q_d(t_k) and
 * gives the voltage u_k (zero-order hold); one RK4 step of length dt gives x_{k+1}.
 * Output row k (FJ_NCOLS reals, columns FJ_COL_* of fj_config.h): x_k, u_k, e_k, i_d,k,
 * i_e,k, v_k. The problem struct fj_problem is generated into fj_config.h.
 * A run stops early when the state turns non-finite or exceeds FJ_DIVERGENCE_LIMIT.
 * No heap: the caller provides the workspace (fj_workspace_size reals) and the output.
 */
#ifndef FJ_CLOSED_LOOP_H
#define FJ_CLOSED_LOOP_H

#include <stddef.h>

#include "fj_config.h"
#include "fj_operator.h"

#define FJ_DIVERGENCE_LIMIT 1e6

/* Reals of workspace fj_run needs for this problem. */
long fj_workspace_size(const fj_problem *pb);

/* Run the closed loop. Writes at most steps+1 rows to `out`; returns the number of rows
 * written and sets *diverged. Returns -1 if a generated function reports an error. */
long fj_run(const fj_problem *pb, fj_real *work, fj_real *out, int *diverged);

/* The ABI as compiled: fills offsets[] with offsetof of each member (in the order of
 * FJ_PROBLEM_FIELDS / FJ_OPERATOR_FIELDS) and returns sizeof the struct. */
long fj_abi_problem(long *offsets);
long fj_abi_operator(long *offsets);

#endif
