/* The fracjoint closed loop in C: see fj_closed_loop.h. */
#include <math.h>
#include <stddef.h>

#include "fj_closed_loop.h"

#define FJ_PI 3.14159265358979323846

/* Largest work arrays of the generated functions used here. */
#define FJ_MAX(a, b) ((a) > (b) ? (a) : (b))
#define FJ_SZ_W FJ_MAX(FJ_MAX(FJ_MAX(fj_plant_rk4_SZ_W, fj_motor_accel_SZ_W), fj_fk_SZ_W), \
                       FJ_MAX(FJ_MAX(fj_controller_exact_SZ_W, fj_controller_filtered_SZ_W), \
                              fj_reference_SZ_W))
#define FJ_SZ_IW FJ_MAX(FJ_MAX(FJ_MAX(fj_plant_rk4_SZ_IW, fj_motor_accel_SZ_IW), fj_fk_SZ_IW), \
                        FJ_MAX(FJ_MAX(fj_controller_exact_SZ_IW, fj_controller_filtered_SZ_IW), \
                               fj_reference_SZ_IW))

long fj_abi_problem(long *offsets)
{
    long i = 0;
#define FJ_OFFSET(member) offsets[i++] = (long)offsetof(fj_problem, member);
    FJ_PROBLEM_FIELDS(FJ_OFFSET)
#undef FJ_OFFSET
    return (long)sizeof(fj_problem);
}

long fj_abi_operator(long *offsets)
{
    long i = 0;
#define FJ_OFFSET(member) offsets[i++] = (long)offsetof(fj_operator, member);
    FJ_OPERATOR_FIELDS(FJ_OFFSET)
#undef FJ_OFFSET
    return (long)sizeof(fj_operator);
}

long fj_state_size(void)
{
    return (long)sizeof(fj_state);
}

long fj_workspace_size(const fj_problem *pb)
{
    return fj_operator_memory_size(&pb->outer, FJ_N) + fj_operator_memory_size(&pb->inner, FJ_N)
           + FJ_SZ_W + 1 + pb->delay_steps * FJ_N;
}

/* The delay line of the voltages (oldest first), after the operators and the work. */
static fj_real *delay_line(const fj_problem *pb, fj_real *work)
{
    return work + fj_operator_memory_size(&pb->outer, FJ_N)
           + fj_operator_memory_size(&pb->inner, FJ_N) + FJ_SZ_W + 1;
}

long fj_max_rows(const fj_problem *pb)
{
    return pb->steps / (pb->record_every > 0 ? pb->record_every : 1) + 2;
}

/* Call a generated function with its fixed-size argument arrays. */
typedef int (*fj_generated)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *,
                            int);

static int call(fj_generated f, const casadi_real **arg, casadi_real **res, casadi_real *w)
{
    casadi_int iw[FJ_SZ_IW + 1];
    return f(arg, res, iw, w, 0);
}

static int finite_and_bounded(const fj_real *x)
{
    int i;
    for (i = 0; i < FJ_NX; ++i) {
        if (!(fabs(x[i]) <= FJ_DIVERGENCE_LIMIT)) return 0;  /* false for NaN too */
    }
    return 1;
}

/* q_d(t_k) and the task-space target x_d(t_k): from the caller's table (x_d = fk(q_d)), or
 * from the generated reference with angles unwrapped against q_prev. */
static int reference(const fj_problem *pb, long k, fj_real *z, fj_real *q_prev, fj_real *q_d,
                     fj_real *x_d, fj_real *w)
{
    int j;
    fj_real t = k * pb->dt;
    if (pb->q_ref != NULL) {
        const casadi_real *arg[fj_fk_SZ_ARG];
        casadi_real *res[fj_fk_SZ_RES];
        for (j = 0; j < FJ_N; ++j) q_d[j] = pb->q_ref[(k - pb->ref_first) * FJ_N + j];
        arg[0] = q_d; arg[1] = pb->p;
        res[0] = x_d;
        return call(fj_fk, arg, res, w);
    } else {
        fj_real z_next[FJ_NZ];
        const casadi_real *arg[fj_reference_SZ_ARG];
        casadi_real *res[fj_reference_SZ_RES];
        arg[0] = &t; arg[1] = pb->traj; arg[2] = z; arg[3] = pb->p;
        res[0] = q_d; res[1] = x_d; res[2] = z_next;
        if (call(fj_reference, arg, res, w)) return 1;
        for (j = 0; j < FJ_NZ; ++j) z[j] = z_next[j];
        for (j = 0; j < FJ_N && k > 0; ++j) {
            q_d[j] += 2 * FJ_PI * floor((q_prev[j] - q_d[j]) / (2 * FJ_PI) + 0.5);
        }
        for (j = 0; j < FJ_N; ++j) q_prev[j] = q_d[j];
        return 0;
    }
}

/* Fold sample k (its output row and the tracking error of the tip) into the metrics. */
static void fold(fj_state *st, const fj_real *row, const fj_real *tip, const fj_real *x_d)
{
    double e2 = 0, e, task2 = 0, task;
    int j;
    for (j = 0; j < FJ_NTASK; ++j) task2 += ((double)tip[j] - x_d[j]) * ((double)tip[j] - x_d[j]);
    for (j = 0; j < FJ_N; ++j) {
        double ej = row[FJ_COL_E + j], uj = fabs(row[FJ_COL_U + j]);
        double ij = fabs(row[FJ_COL_I_E + j]);
        e2 += ej * ej;
        if (uj > st->u_max) st->u_max = uj;
        if (ij > st->ie_max) st->ie_max = ij;
    }
    e = sqrt(e2);
    task = sqrt(task2);
    st->e2_sum += e2;
    st->e_final = e;
    if (e > st->e_max) st->e_max = e;
    if (task > st->task_max) st->task_max = task;
}

void fj_begin(const fj_problem *pb, fj_state *st, fj_real *work)
{
    fj_real *mem1 = work, *mem2 = mem1 + fj_operator_memory_size(&pb->outer, FJ_N);
    int j;
    fj_operator_reset(&pb->outer, mem1, &st->head1, FJ_N);
    fj_operator_reset(&pb->inner, mem2, &st->head2, FJ_N);
    for (j = 0; j < pb->delay_steps * FJ_N; ++j)
        delay_line(pb, work)[j] = pb->u_hold != NULL ? pb->u_hold[j % FJ_N] : 0;
    for (j = 0; j < FJ_NX; ++j) st->x[j] = pb->x0[j];
    for (j = 0; j < FJ_NZ; ++j) st->z[j] = pb->z0[j];
    for (j = 0; j < FJ_N; ++j) {
        st->filt[j] = st->x[3 * FJ_N + j];  /* the derivative filter starts at the motor rate */
        st->q_prev[j] = 0;
    }
    st->k = 0;
    st->finished = st->diverged = 0;
    st->e2_sum = st->e_max = st->e_final = st->task_max = st->u_max = st->ie_max = 0;
}

long fj_advance(const fj_problem *pb, fj_state *st, fj_real *work, long samples, fj_real *out,
                fj_real *tips)
{
    fj_real x_next[FJ_NX], thdd[FJ_N], q_d[FJ_N], x_d[FJ_NTASK], tip[FJ_NTASK], row[FJ_NCOLS];
    fj_real hist1[FJ_N], hist2[FJ_N], filt_next[FJ_N], zero[FJ_N];
    fj_real gain1 = fj_operator_gain(&pb->outer), gain2 = fj_operator_gain(&pb->inner);
    fj_real *mem1 = work, *mem2 = mem1 + fj_operator_memory_size(&pb->outer, FJ_N);
    fj_real *w = mem2 + fj_operator_memory_size(&pb->inner, FJ_N);
    fj_real *u = row + FJ_COL_U, *e = row + FJ_COL_E, *i_d = row + FJ_COL_I_D;
    fj_real *i_e = row + FJ_COL_I_E, *v = row + FJ_COL_V;
    fj_generated controller = pb->accel_filtered ? fj_controller_filtered : fj_controller_exact;
    long every = pb->record_every > 0 ? pb->record_every : 1, rows = 0, k, stop = st->k + samples;
    int j;

    for (j = 0; j < FJ_N; ++j) zero[j] = 0;
    if (stop > pb->steps + 1) stop = pb->steps + 1;
    for (k = st->k; k < stop && !st->finished; ++k) {
        const casadi_real *arg[FJ_MAX(fj_plant_rk4_SZ_ARG, fj_controller_exact_SZ_ARG)];
        casadi_real *res[FJ_MAX(fj_plant_rk4_SZ_RES, fj_controller_exact_SZ_RES)];
        fj_real *x = st->x;
        int last = k == pb->steps;

        if (reference(pb, k, st->z, st->q_prev, q_d, x_d, w)) return -1;
        /* measured motor acceleration: the plant's own theta'' at x_k */
        arg[0] = x; arg[1] = pb->p;
        res[0] = thdd;
        if (call(fj_motor_accel, arg, res, w)) return -1;

        fj_operator_history(&pb->outer, mem1, st->head1, FJ_N, hist1);
        fj_operator_history(&pb->inner, mem2, st->head2, FJ_N, hist2);
        arg[0] = x; arg[1] = thdd; arg[2] = q_d; arg[3] = hist1; arg[4] = hist2;
        arg[5] = &gain1; arg[6] = &gain2; arg[7] = st->filt; arg[8] = pb->k; arg[9] = &pb->dt;
        res[0] = u; res[1] = e; res[2] = i_d; res[3] = i_e; res[4] = v; res[5] = filt_next;
        if (call(controller, arg, res, w)) return -1;
        if (pb->delay_steps > 0) {  /* apply the oldest voltage, queue the new one */
            fj_real *line = delay_line(pb, work), newest;
            long i, size = pb->delay_steps * FJ_N;
            for (j = 0; j < FJ_N; ++j) {
                newest = u[j];
                u[j] = line[j];
                for (i = j; i + FJ_N < size; i += FJ_N) line[i] = line[i + FJ_N];
                line[size - FJ_N + j] = newest;
            }
        }
        for (j = 0; j < FJ_NX; ++j) row[FJ_COL_Q + j] = x[j];
        arg[0] = x; arg[1] = pb->p;
        res[0] = tip;
        if (call(fj_fk, arg, res, w)) return -1;
        fold(st, row, tip, x_d);

        if (!last) {
            fj_operator_update(&pb->outer, mem1, &st->head1, FJ_N, e);
            fj_operator_update(&pb->inner, mem2, &st->head2, FJ_N, i_e);
            for (j = 0; j < FJ_N; ++j) st->filt[j] = filt_next[j];
            arg[0] = x; arg[1] = u; arg[2] = pb->p; arg[3] = zero; arg[4] = &pb->dt;
            res[0] = x_next;
            if (call(fj_plant_rk4, arg, res, w)) return -1;
            if (finite_and_bounded(x_next)) {
                for (j = 0; j < FJ_NX; ++j) x[j] = x_next[j];
            } else {
                st->diverged = last = 1;
            }
        }
        if (k % every == 0 || last) {
            for (j = 0; j < FJ_NCOLS; ++j) out[rows * FJ_NCOLS + j] = row[j];
            for (j = 0; j < FJ_NTASK && tips != NULL; ++j) tips[FJ_NTASK * rows + j] = tip[j];
            ++rows;
        }
        if (last) st->finished = 1;
    }
    st->k = k;
    return rows;
}

void fj_metrics(const fj_state *st, double *m)
{
    m[0] = (double)st->k;
    m[1] = st->e2_sum;
    m[2] = st->e_max;
    m[3] = st->e_final;
    m[4] = st->task_max;
    m[5] = st->u_max;
    m[6] = st->ie_max;
    m[7] = st->diverged;
    m[8] = st->finished;
}

long fj_run(const fj_problem *pb, fj_real *work, fj_real *out, int *diverged)
{
    fj_state st;
    long rows;
    fj_begin(pb, &st, work);
    rows = fj_advance(pb, &st, work, pb->steps + 1, out, NULL);
    *diverged = st.diverged;
    return rows;
}
