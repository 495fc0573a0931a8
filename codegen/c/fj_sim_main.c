/* fracjoint_sim: run a closed loop from a run file, without Python.
 *
 *   fracjoint_sim RUN_FILE [OUT.csv]
 *
 * The run file (written by `fracjoint build --scenario`, or by
 * fracjoint.sim.core.compiled.write_run_file) is a list of named fields, each a name, a
 * count and that many numbers; operators read
 * `outer|inner gl|filter|gl_full|gl_soe ROWS TERMS COUNT c...`. The result goes to OUT.csv
 * (or standard output): t, then x (5n), u, e, i_d, i_e, v for every record_every-th sample
 * and the last, written as the run goes (bounded memory besides the operators'); the
 * metrics go to standard error. Exit status: 0 finished, 1 diverged, 2 bad input.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fj_closed_loop.h"

#define CHUNK 4096L  /* samples per call of fj_advance */

/* Column blocks of an output row, FJ_N columns each (fj_config.h). */
static const char *const COLUMNS[FJ_NBLOCKS] = {FJ_COLUMN_BLOCKS};

static int fail(const char *what, const char *name)
{
    fprintf(stderr, "fracjoint_sim: %s: %s\n", what, name);
    return 2;
}

/* Read `name count v1 .. vcount` into a fresh array (count must equal `want` if > 0). */
static fj_real *read_field(FILE *in, const char *name, long want, long *count)
{
    char key[64];
    long i;
    fj_real *values;
    if (fscanf(in, "%63s %ld", key, count) != 2 || strcmp(key, name) != 0) return NULL;
    if (*count < 1 || (want > 0 && *count != want)) return NULL;
    values = malloc(sizeof(fj_real) * (size_t)*count);
    if (values == NULL) return NULL;
    for (i = 0; i < *count; ++i) {
        double value;
        if (fscanf(in, "%lf", &value) != 1) {
            free(values);
            return NULL;
        }
        values[i] = (fj_real)value;
    }
    return values;
}

static int read_operator(FILE *in, const char *name, fj_operator *op, fj_real **coef)
{
    char key[64], kind[16];
    long rows, terms, count, i;
    if (fscanf(in, "%63s %15s %ld %ld %ld", key, kind, &rows, &terms, &count) != 5) return 1;
    if (strcmp(key, name) != 0 || rows < 1 || rows > 2147483646L || terms < 0 || count < 1)
        return 1;
    if (strcmp(kind, "gl") == 0 && count == rows + 1) op->kind = FJ_GL;
    else if (strcmp(kind, "gl_full") == 0 && count == rows + 1 && terms >= 1
             && (terms & (terms - 1)) == 0 && terms < 1073741824L)
        op->kind = FJ_GL_FULL;
    else if (strcmp(kind, "gl_soe") == 0 && count == rows + 1 + 2 * terms) op->kind = FJ_GL_SOE;
    else if (strcmp(kind, "filter") == 0 && count == 3 * rows + 1)  /* modal form */
        op->kind = FJ_FILTER;
    else return 1;
    *coef = malloc(sizeof(fj_real) * (size_t)count);
    if (*coef == NULL) return 1;
    for (i = 0; i < count; ++i) {
        double value;
        if (fscanf(in, "%lf", &value) != 1) return 1;
        (*coef)[i] = (fj_real)value;
    }
    op->rows = (int)rows;
    op->terms = (int)terms;
    op->c = *coef;
    return 0;
}

int main(int argc, char **argv)
{
    static const char *const METRICS[FJ_NMETRICS] = {FJ_METRIC_NAMES};
    fj_problem pb;
    fj_state st;
    FILE *in, *out;
    fj_real *p, *k, *x0, *traj, *z0, *steps, *dt, *accel, *every, *delay, *hold;
    fj_real *c1 = NULL, *c2 = NULL;
    fj_real *work, *rows;
    double metrics[FJ_NMETRICS];
    long count, n, i, j, written = 0;
    int status;

    if (argc < 2 || argc > 3) {
        fprintf(stderr, "usage: fracjoint_sim RUN_FILE [OUT.csv]\n");
        return 2;
    }
    in = fopen(argv[1], "r");
    if (in == NULL) return fail("cannot open run file", argv[1]);
    steps = read_field(in, "steps", 1, &count);
    dt = steps ? read_field(in, "dt", 1, &count) : NULL;
    p = dt ? read_field(in, "p", FJ_NP, &count) : NULL;
    k = p ? read_field(in, "k", FJ_NK, &count) : NULL;
    x0 = k ? read_field(in, "x0", FJ_NX, &count) : NULL;
    traj = x0 ? read_field(in, "traj", FJ_NTRAJ, &count) : NULL;
    z0 = traj ? read_field(in, "z0", FJ_NZ, &count) : NULL;
    accel = z0 ? read_field(in, "accel_filtered", 1, &count) : NULL;
    every = accel ? read_field(in, "record_every", 1, &count) : NULL;
    delay = every ? read_field(in, "delay_steps", 1, &count) : NULL;
    hold = delay ? read_field(in, "u_hold", FJ_N, &count) : NULL;
    if (hold == NULL || read_operator(in, "outer", &pb.outer, &c1)
        || read_operator(in, "inner", &pb.inner, &c2) || *steps < 1 || *dt <= 0
        || *every < 1 || *delay < 0) {
        fclose(in);
        return fail("malformed run file (see fj_sim_main.c for the format), or it was made "
                    "for a model with another number of links", argv[1]);
    }
    fclose(in);
    pb.steps = (long)*steps;
    pb.dt = *dt;
    pb.p = p;
    pb.k = k;
    pb.x0 = x0;
    pb.q_ref = NULL;
    pb.ref_first = 0;
    for (i = 0; i < FJ_NTRAJ; ++i) pb.traj[i] = traj[i];
    for (i = 0; i < FJ_NZ; ++i) pb.z0[i] = z0[i];
    pb.accel_filtered = *accel != 0;
    pb.record_every = (long)*every;
    pb.delay_steps = (long)*delay;
    pb.u_hold = hold;

    work = malloc(sizeof(fj_real) * (size_t)fj_workspace_size(&pb));
    rows = malloc(sizeof(fj_real) * (size_t)(CHUNK + 1) * FJ_NCOLS);
    if (work == NULL || rows == NULL) return fail("out of memory", argv[1]);
    out = argc == 3 ? fopen(argv[2], "w") : stdout;
    if (out == NULL) return fail("cannot write", argv[2]);
    fprintf(out, "t");
    for (j = 0; j < FJ_NCOLS; ++j) fprintf(out, ",%s_%ld", COLUMNS[j / FJ_N], j % FJ_N + 1);
    fprintf(out, "\n");
    fj_begin(&pb, &st, work);
    while (!st.finished) {
        long every = pb.record_every, next = (st.k + every - 1) / every * every;
        n = fj_advance(&pb, &st, work, CHUNK, rows, NULL);
        if (n < 0) return fail("a generated function failed", argv[1]);
        for (i = 0; i < n; ++i) {  /* recorded: multiples of record_every, then the last */
            long sample = next + i * every < st.k ? next + i * every : st.k - 1;
            fprintf(out, "%.17g", (double)(sample * pb.dt));
            for (j = 0; j < FJ_NCOLS; ++j) fprintf(out, ",%.17g", (double)rows[i * FJ_NCOLS + j]);
            fprintf(out, "\n");
        }
        written += n;
    }
    fj_metrics(&st, metrics);
    status = st.diverged ? 1 : 0;
    if (out != stdout) fclose(out);
    fprintf(stderr, "fracjoint_sim: %ld samples, %ld rows%s;", st.k, written,
            st.diverged ? ", diverged" : "");
    for (i = 1; i < 7; ++i) fprintf(stderr, " %s %.17g", METRICS[i], metrics[i]);
    fprintf(stderr, "\n");
    free(rows);
    free(work);
    free(c1);
    free(c2);
    free(p);
    free(k);
    free(x0);
    free(traj);
    free(z0);
    free(steps);
    free(dt);
    free(accel);
    free(every);
    free(delay);
    free(hold);
    return status;
}
