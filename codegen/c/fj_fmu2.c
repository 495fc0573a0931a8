/* FMI 2.0 Co-Simulation wrapper of the fracjoint C harness (plant, controller, closed loop).
 *
 * The variables (value references, names, start values, bounds, what each one is) come from
 * fj_fmu_vars.h, which `fracjoint export fmu` writes from the same description as the
 * modelDescription.xml (fracjoint.codegen.fmu, built on fracjoint.derive.layout). Every real
 * variable lives at r[value reference]; the plant parameters p and the controller
 * parameters k are contiguous there, in the order of their layouts, so the harness reads
 * them in place. FJ_FMU_KIND selects the kind: 0 plant, 1 controller, 2 closed loop.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fj_closed_loop.h"
#include "fj_fmu_vars.h"
#include "fj_operator.h"

#define FJ_FMU_CHUNK 256 /* rows per call of fj_advance */
#define FJ_FMU_PI 3.14159265358979323846

typedef struct {
    fmi2CallbackFunctions cb;
    fmi2String name;
    fmi2Boolean logging;
    int initialized, failed;
    double r[FJ_FMU_NV];
    double start_time, stop_time, t;
    long k;                         /* samples taken */
    /* closed loop and controller */
    fj_problem pb;
    fj_state st;
    fj_real *work;                  /* harness workspace / operator memory */
    long work_size;
    fj_real *c1, *c2;               /* operator coefficients */
    fj_real *q_ref;                 /* closed loop: the reference of the whole run */
    long heads[2];
    fj_real filt[FJ_N];
    fj_real x0[FJ_NX];
    fj_real rows[FJ_FMU_CHUNK * FJ_NCOLS], tips[2 * FJ_FMU_CHUNK];
    int dirty;                      /* controller: outputs not yet evaluated for the inputs */
    /* plant */
    fj_real x[FJ_NX];
} fj_fmu;

typedef struct {                    /* a saved state (fmi2GetFMUstate) */
    double r[FJ_FMU_NV];
    double t;
    long k, heads[2];
    fj_real filt[FJ_N], x[FJ_NX];
    fj_real *work;
    long work_size;
} fj_fmu_saved;

static void say(fj_fmu *m, fmi2Status status, const char *category, const char *fmt, double a,
                const char *what)
{
    char text[512];
    if (m->cb.logger == NULL) return;
    snprintf(text, sizeof text, fmt, what, a);
    m->cb.logger(m->cb.componentEnvironment, m->name, status, category, "%s", text);
}

static fmi2Status fail(fj_fmu *m, const char *fmt, double a, const char *what)
{
    say(m, fmi2Error, "logStatusError", fmt, a, what);
    return fmi2Error;
}

/* Whether value v may go to variable vr (finite, within its bounds). */
static int admissible(int vr, double v)
{
    if (!isfinite(v)) return 0;
    if (fj_fmu_bound[vr] == 1 && !(v > fj_fmu_min[vr])) return 0;
    if (fj_fmu_bound[vr] == 2 && !(v >= fj_fmu_min[vr])) return 0;
    return 1;
}

/* ---------------------------------------------------------------- generated helpers */

typedef int (*fj_generated)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *,
                            int);

static int call(fj_generated f, const casadi_real **arg, casadi_real **res)
{
    casadi_int iw[64];
    casadi_real w[FJ_FMU_SZ_W + 1];
    return f(arg, res, iw, w, 0);
}

#if FJ_FMU_KIND != 1
/* Rest at static equilibrium holding q0: theta = q + K^-1 g(q), i = km^-1 g(q). */
static int equilibrium(const fj_real *p, const fj_real *q0, fj_real *x)
{
    fj_real g[FJ_N];
    const casadi_real *arg[2];
    casadi_real *res[1];
    int j;
    arg[0] = q0; arg[1] = p; res[0] = g;
    if (call(fj_fmu_gravity, arg, res)) return 1;
    for (j = 0; j < FJ_N; ++j) {
        x[j] = q0[j];
        x[FJ_N + j] = 0;
        x[2 * FJ_N + j] = q0[j] + g[j] / p[FJ_FMU_P_K + j];
        x[3 * FJ_N + j] = 0;
        x[4 * FJ_N + j] = g[j] / p[FJ_FMU_P_KM + j];
    }
    return 0;
}
#endif

#if FJ_FMU_KIND != 0
/* Coefficients of one operator: GL weights h^lambda w_j computed here (so the order is a
 * parameter), or the exported table of the other methods. */
static fj_real *coefficients(fj_fmu *m, int which, long count)
{
    double lam = m->r[which ? FJ_FMU_VR_LAMBDA2 : FJ_FMU_VR_LAMBDA1], alpha = -lam;
    double h = m->r[FJ_FMU_VR_DT];
    fj_real *c;
    long j;
#if FJ_FMU_GL
    c = (fj_real *)malloc((size_t)count * sizeof(fj_real));
    if (c == NULL) return NULL;
    c[0] = 1;
    for (j = 1; j < count; ++j) c[j] = c[j - 1] * (1.0 - (1.0 + alpha) / (double)j);
    h = pow(h, -alpha);
    for (j = 0; j < count; ++j) c[j] *= h;
#else
    const double *table = which ? fj_fmu_c2 : fj_fmu_c1;
    (void)alpha; (void)h;
    count = which ? FJ_FMU_NC2 : FJ_FMU_NC1;
    c = (fj_real *)malloc((size_t)count * sizeof(fj_real));
    if (c == NULL) return NULL;
    for (j = 0; j < count; ++j) c[j] = table[j];
#endif
    return c;
}

/* The operators of a run of `samples` samples, their memory and the harness workspace. */
static fmi2Status setup_operators(fj_fmu *m, long samples)
{
    fj_operator *ops[2];
    int i;
    ops[0] = &m->pb.outer; ops[1] = &m->pb.inner;
#if !FJ_FMU_GL
    if (m->r[FJ_FMU_VR_LAMBDA1] != fj_fmu_start[FJ_FMU_VR_LAMBDA1]
        || m->r[FJ_FMU_VR_LAMBDA2] != fj_fmu_start[FJ_FMU_VR_LAMBDA2])
        return fail(m, "%s: the orders of this operator method are fixed at export (%g); "
                    "export the FMU again for other orders", fj_fmu_start[FJ_FMU_VR_LAMBDA1],
                    FJ_FMU_METHOD);
#endif
    for (i = 0; i < 2; ++i) {
        long count = FJ_FMU_GL_FULL ? samples : FJ_FMU_WINDOW;
        fj_real *c = coefficients(m, i, count < 2 ? 2 : count);
        if (c == NULL) return fail(m, "%s: out of memory (%g samples)", (double)samples, "setup");
        if (i == 0) m->c1 = c; else m->c2 = c;
        ops[i]->c = c;
#if FJ_FMU_GL
        ops[i]->kind = FJ_FMU_GL_FULL ? FJ_GL_FULL : FJ_GL;
        ops[i]->rows = (int)((count < 2 ? 2 : count) - 1);
        ops[i]->terms = FJ_FMU_GL_FULL ? FJ_FMU_GL_BLOCK : 0;
#else
        ops[i]->kind = i ? FJ_FMU_KIND2 : FJ_FMU_KIND1;
        ops[i]->rows = i ? FJ_FMU_ROWS2 : FJ_FMU_ROWS1;
        ops[i]->terms = i ? FJ_FMU_TERMS2 : FJ_FMU_TERMS1;
#endif
    }
    m->work_size = fj_workspace_size(&m->pb);
    m->work = (fj_real *)calloc((size_t)m->work_size, sizeof(fj_real));
    if (m->work == NULL) return fail(m, "%s: out of memory (%g reals)", (double)m->work_size,
                                     "setup");
    return fmi2OK;
}
#endif

/* ---------------------------------------------------------------- the three kinds */

#if FJ_FMU_KIND == 0 /* plant */
static fmi2Status outputs(fj_fmu *m)
{
    const casadi_real *arg[2];
    casadi_real *res[1];
    fj_real thdd[FJ_N], tip[2];
    int j;
    arg[0] = m->x; arg[1] = m->r + FJ_FMU_VR_P; res[0] = thdd;
    if (call(fj_motor_accel, arg, res)) return fail(m, "%s failed (%g)", 0, "fj_motor_accel");
    res[0] = tip;
    if (call(fj_fk, arg, res)) return fail(m, "%s failed (%g)", 0, "fj_fk");
    for (j = 0; j < FJ_NX; ++j) m->r[FJ_FMU_VR_OUT + j] = m->x[j];
    for (j = 0; j < FJ_N; ++j) m->r[FJ_FMU_VR_OUT + FJ_NX + j] = thdd[j];
    m->r[FJ_FMU_VR_OUT + FJ_NX + FJ_N] = tip[0];
    m->r[FJ_FMU_VR_OUT + FJ_NX + FJ_N + 1] = tip[1];
    return fmi2OK;
}

static fmi2Status initialize(fj_fmu *m)
{
    if (equilibrium(m->r + FJ_FMU_VR_P, m->r + FJ_FMU_VR_Q0, m->x))
        return fail(m, "%s failed (%g)", 0, "the static equilibrium");
    return outputs(m);
}

static fmi2Status step(fj_fmu *m, double h)
{
    double sub = m->r[FJ_FMU_VR_SUBSTEP];
    long steps = (long)ceil(h / sub - 1e-9), s;
    fj_real next[FJ_NX], hs;
    const casadi_real *arg[5];
    casadi_real *res[1];
    int j;
    if (steps < 1) steps = 1;
    hs = h / (double)steps;
    for (s = 0; s < steps; ++s) {
        arg[0] = m->x; arg[1] = m->r + FJ_FMU_VR_U; arg[2] = m->r + FJ_FMU_VR_P;
        arg[3] = m->r + FJ_FMU_VR_PHI; arg[4] = &hs; res[0] = next;
        if (call(fj_plant_rk4, arg, res)) return fail(m, "%s failed (%g)", 0, "fj_plant_rk4");
        for (j = 0; j < FJ_NX; ++j) {
            if (!(fabs(next[j]) <= FJ_DIVERGENCE_LIMIT))
                return fail(m, "%s: the plant state diverged at t = %g s", m->t + s * hs,
                            "doStep");
        }
        for (j = 0; j < FJ_NX; ++j) m->x[j] = next[j];
    }
    return outputs(m);
}
#endif

#if FJ_FMU_KIND == 1 /* controller */
/* u, e, i_d, i_e, v for the inputs now, with the memory of the samples before. */
static fmi2Status evaluate(fj_fmu *m, fj_real *e, fj_real *i_e, fj_real *filt_next)
{
    fj_real hist1[FJ_N], hist2[FJ_N], gain1, gain2, *o = m->r + FJ_FMU_VR_OUT;
    fj_real *mem1 = m->work, *mem2 = mem1 + fj_operator_memory_size(&m->pb.outer, FJ_N);
    const casadi_real *arg[10];
    casadi_real *res[6];
    int j;
    if (m->k == 0) {
        for (j = 0; j < FJ_N; ++j) m->filt[j] = m->r[FJ_FMU_VR_X + 3 * FJ_N + j];
    }
    gain1 = fj_operator_gain(&m->pb.outer);
    gain2 = fj_operator_gain(&m->pb.inner);
    fj_operator_history(&m->pb.outer, mem1, m->heads[0], FJ_N, hist1);
    fj_operator_history(&m->pb.inner, mem2, m->heads[1], FJ_N, hist2);
    arg[0] = m->r + FJ_FMU_VR_X; arg[1] = m->r + FJ_FMU_VR_THDD; arg[2] = m->r + FJ_FMU_VR_QD;
    arg[3] = hist1; arg[4] = hist2; arg[5] = &gain1; arg[6] = &gain2; arg[7] = m->filt;
    arg[8] = m->r + FJ_FMU_VR_K; arg[9] = &m->r[FJ_FMU_VR_DT];
    res[0] = o; res[1] = e; res[2] = o + 2 * FJ_N; res[3] = i_e; res[4] = o + 4 * FJ_N;
    res[5] = filt_next;
    if (call(FJ_FMU_ACCEL_FILTERED ? fj_controller_filtered : fj_controller_exact, arg, res))
        return fail(m, "%s failed (%g)", 0, "the controller");
    for (j = 0; j < FJ_N; ++j) {
        o[FJ_N + j] = e[j];
        o[3 * FJ_N + j] = i_e[j];
    }
    for (j = 0; j < 5 * FJ_N; ++j) {
        if (!isfinite(o[j])) return fail(m, "%s: non-finite controller output at t = %g s",
                                         m->t, "evaluate");
    }
    m->dirty = 0;
    return fmi2OK;
}

static fmi2Status outputs(fj_fmu *m)
{
    fj_real e[FJ_N], i_e[FJ_N], f[FJ_N];
    return m->dirty ? evaluate(m, e, i_e, f) : fmi2OK;
}

static fmi2Status initialize(fj_fmu *m)
{
    fmi2Status s;
    m->pb.dt = m->r[FJ_FMU_VR_DT];
    m->pb.steps = (long)floor((m->stop_time - m->start_time) / m->pb.dt + 0.5);
    s = setup_operators(m, m->pb.steps + 1);
    if (s != fmi2OK) return s;
    fj_operator_reset(&m->pb.outer, m->work, &m->heads[0], FJ_N);
    fj_operator_reset(&m->pb.inner, m->work + fj_operator_memory_size(&m->pb.outer, FJ_N),
                      &m->heads[1], FJ_N);
    m->dirty = 1;
    return outputs(m);
}

static fmi2Status step(fj_fmu *m, double h)
{
    long samples = (long)floor(h / m->pb.dt + 0.5), s;
    fj_real e[FJ_N], i_e[FJ_N], filt_next[FJ_N];
    fj_real *mem2 = m->work + fj_operator_memory_size(&m->pb.outer, FJ_N);
    int j;
    if (samples < 1 || fabs(samples * m->pb.dt - h) > 1e-9 * h)
        return fail(m, "%s: the communication step must be a multiple of dt = %g s",
                    m->pb.dt, "doStep");
    if (m->k + samples > m->pb.steps)
        return fail(m, "%s: past the stop time (%g s)", m->stop_time, "doStep");
    for (s = 0; s < samples; ++s) {
        fmi2Status st = evaluate(m, e, i_e, filt_next);
        if (st != fmi2OK) return st;
        fj_operator_update(&m->pb.outer, m->work, &m->heads[0], FJ_N, e);
        fj_operator_update(&m->pb.inner, mem2, &m->heads[1], FJ_N, i_e);
        for (j = 0; j < FJ_N; ++j) m->filt[j] = filt_next[j];
        ++m->k;
    }
    m->dirty = 1;
    return fmi2OK;
}
#endif

#if FJ_FMU_KIND == 2 /* closed loop */
/* Output variables from the last row of fj_advance and its tip. */
static void publish(fj_fmu *m, const fj_real *row, const fj_real *tip, long k)
{
    fj_real ext[FJ_FMU_NEXT];
    double t = k * m->pb.dt, a = 2 * FJ_FMU_PI * t / m->pb.traj[3];
    int j;
    for (j = 0; j < FJ_NCOLS; ++j) ext[j] = row[j];
    for (j = 0; j < FJ_N; ++j) ext[FJ_NCOLS + j] = row[FJ_COL_E + j] + row[FJ_COL_Q + j];
    ext[FJ_NCOLS + FJ_N] = tip[0];
    ext[FJ_NCOLS + FJ_N + 1] = tip[1];
    ext[FJ_NCOLS + FJ_N + 2] = m->pb.traj[0] + m->pb.traj[2] * cos(a);
    ext[FJ_NCOLS + FJ_N + 3] = m->pb.traj[1] + m->pb.traj[2] * sin(a);
    for (j = 0; j < FJ_FMU_NOUT; ++j) m->r[FJ_FMU_VR_OUT + j] = ext[fj_fmu_out_source[j]];
}

static fmi2Status advance(fj_fmu *m, long samples)
{
    while (samples > 0) {
        long n = samples < FJ_FMU_CHUNK ? samples : FJ_FMU_CHUNK, first = m->st.k, rows;
        rows = fj_advance(&m->pb, &m->st, m->work, n, m->rows, m->tips);
        if (rows < 0) return fail(m, "%s failed (%g)", 0, "a generated function");
        if (rows > 0) publish(m, m->rows + (rows - 1) * FJ_NCOLS, m->tips + 2 * (rows - 1),
                              m->st.k - 1);
        if (m->st.diverged)
            return fail(m, "%s: the closed loop diverged at t = %g s", (m->st.k - 1) * m->pb.dt,
                        "doStep");
        if (m->st.k - first < n) break;
        samples -= n;
    }
    return fmi2OK;
}

static fmi2Status initialize(fj_fmu *m)
{
    fj_real q0[FJ_N], x_d[2], z[FJ_NZ];
    const casadi_real *arg[4];
    casadi_real *res[3];
    double t0 = 0;
    fmi2Status s;
    long i;
    int j;
    m->pb.dt = m->r[FJ_FMU_VR_DT];
    m->pb.steps = (long)floor((m->stop_time - m->start_time) / m->pb.dt + 0.5);
    m->pb.p = m->r + FJ_FMU_VR_P;
    m->pb.k = m->r + FJ_FMU_VR_K;
    m->pb.ref_first = 0;
    for (j = 0; j < FJ_NTRAJ; ++j) m->pb.traj[j] = m->r[FJ_FMU_VR_TRAJ + j];
    for (j = 0; j < FJ_NZ; ++j) m->pb.z0[j] = fj_fmu_z0[j];
    m->pb.accel_filtered = FJ_FMU_ACCEL_FILTERED;
    m->pb.record_every = 1;
    s = setup_operators(m, m->pb.steps + 1);
    if (s != fmi2OK) return s;
    /* the reference of the whole run, before the loop (as the compiled backend does):
     * the generated reference, seeded by the previous sample, angles unwrapped */
    m->q_ref = (fj_real *)malloc((size_t)(m->pb.steps + 1) * FJ_N * sizeof(fj_real));
    if (m->q_ref == NULL) return fail(m, "%s: out of memory (%g samples)",
                                      (double)m->pb.steps, "reference");
    for (j = 0; j < FJ_NZ; ++j) z[j] = m->pb.z0[j];
    for (i = 0; i <= m->pb.steps; ++i) {
        fj_real *q = m->q_ref + i * FJ_N, z_next[FJ_NZ];
        t0 = i * m->pb.dt;
        arg[0] = &t0; arg[1] = m->pb.traj; arg[2] = z; arg[3] = m->pb.p;
        res[0] = q; res[1] = x_d; res[2] = z_next;
        if (call(fj_reference, arg, res)) return fail(m, "%s failed (%g)", 0, "fj_reference");
        for (j = 0; j < FJ_NZ; ++j) z[j] = z_next[j];
        for (j = 0; j < FJ_N && i > 0; ++j)
            q[j] += 2 * FJ_FMU_PI * floor((q[j - FJ_N] - q[j]) / (2 * FJ_FMU_PI) + 0.5);
    }
    m->pb.q_ref = m->q_ref;
    for (j = 0; j < FJ_N; ++j) q0[j] = m->q_ref[j] + m->r[FJ_FMU_VR_Q0OFF + j];
    if (equilibrium(m->pb.p, q0, m->x0)) return fail(m, "%s failed (%g)", 0, "equilibrium");
    m->pb.x0 = m->x0;
    fj_begin(&m->pb, &m->st, m->work);
    return advance(m, 1);
}

static fmi2Status step(fj_fmu *m, double h)
{
    long samples = (long)floor(h / m->pb.dt + 0.5);
    if (samples < 1 || fabs(samples * m->pb.dt - h) > 1e-9 * h)
        return fail(m, "%s: the communication step must be a multiple of dt = %g s",
                    m->pb.dt, "doStep");
    if (m->st.k + samples > m->pb.steps + 1)
        return fail(m, "%s: past the stop time (%g s)", m->stop_time, "doStep");
    return advance(m, samples);
}
#endif

/* ---------------------------------------------------------------- FMI 2 functions */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n,
                               const fmi2String categories[])
{
    (void)n; (void)categories;
    ((fj_fmu *)c)->logging = on;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid,
                              fmi2String location, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean logging)
{
    fj_fmu *m;
    int i;
    (void)location; (void)visible;
    if (type != fmi2CoSimulation || guid == NULL || strcmp(guid, FJ_FMU_GUID) != 0) {
        if (functions != NULL && functions->logger != NULL)
            functions->logger(functions->componentEnvironment, name, fmi2Error,
                              "logStatusError", "fmi2Instantiate: wrong GUID or FMU type "
                              "(this FMU is for Co-Simulation, GUID %s)", FJ_FMU_GUID);
        return NULL;
    }
    m = (fj_fmu *)calloc(1, sizeof(fj_fmu));
    if (m == NULL) return NULL;
    if (functions != NULL) m->cb = *functions;
    m->name = name;
    m->logging = logging;
    for (i = 0; i < FJ_FMU_NV; ++i) m->r[i] = fj_fmu_start[i];
    m->stop_time = FJ_FMU_STOP;
    return m;
}

static void release(fj_fmu *m)
{
    free(m->work); free(m->c1); free(m->c2); free(m->q_ref);
    m->work = m->c1 = m->c2 = m->q_ref = NULL;
}

void fmi2FreeInstance(fmi2Component c)
{
    if (c == NULL) return;
    release((fj_fmu *)c);
    free(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolerance_defined, fmi2Real tol,
                               fmi2Real start, fmi2Boolean stop_defined, fmi2Real stop)
{
    fj_fmu *m = (fj_fmu *)c;
    (void)tolerance_defined; (void)tol;
    if (start != 0) return fail(m, "%s: the start time must be 0 (got %g)", start,
                                "fmi2SetupExperiment");
    m->start_time = start;
    if (stop_defined) m->stop_time = stop;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    fj_fmu *m = (fj_fmu *)c;
    fmi2Status s;
    int i;
    for (i = 0; i < FJ_FMU_NV; ++i) {
        if (fj_fmu_causality[i] != FJ_OUTPUT && !admissible(i, m->r[i]))
            return fail(m, "%s = %g is invalid (see its description)", m->r[i], fj_fmu_names[i]);
    }
    m->t = m->start_time;
    m->k = 0;
    s = initialize(m);
    if (s != fmi2OK) {
        m->failed = 1;
        return s;
    }
    m->initialized = 1;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c)
{
    fj_fmu *m = (fj_fmu *)c;
    int i;
    release(m);
    for (i = 0; i < FJ_FMU_NV; ++i) m->r[i] = fj_fmu_start[i];
    m->initialized = m->failed = 0;
    m->k = 0;
    m->stop_time = FJ_FMU_STOP;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                       fmi2Real value[])
{
    fj_fmu *m = (fj_fmu *)c;
    size_t i;
#if FJ_FMU_KIND == 1
    if (m->initialized && !m->failed && outputs(m) != fmi2OK) return fmi2Error;
#endif
    for (i = 0; i < n; ++i) {
        if (vr[i] >= FJ_FMU_NV) return fail(m, "%s: unknown value reference %g", vr[i],
                                            "fmi2GetReal");
        value[i] = m->r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                       const fmi2Real value[])
{
    fj_fmu *m = (fj_fmu *)c;
    size_t i;
    for (i = 0; i < n; ++i) {
        unsigned int v = vr[i];
        if (v >= FJ_FMU_NV) return fail(m, "%s: unknown value reference %g", v, "fmi2SetReal");
        if (fj_fmu_causality[v] == FJ_OUTPUT)
            return fail(m, "%s is an output (value %g not set)", value[i], fj_fmu_names[v]);
        if (m->initialized && fj_fmu_causality[v] == FJ_FIXED)
            return fail(m, "%s is a fixed parameter: set it before initialization (%g)",
                        value[i], fj_fmu_names[v]);
        if (!admissible((int)v, value[i]))
            return fail(m, "%s = %g is invalid (see its description)", value[i],
                        fj_fmu_names[v]);
    }
    for (i = 0; i < n; ++i) m->r[vr[i]] = value[i];
#if FJ_FMU_KIND == 1
    m->dirty = 1;
#endif
    return fmi2OK;
}

static fmi2Status no_variables(fj_fmu *m, size_t n, const char *what)
{
    return n == 0 ? fmi2OK : fail(m, "%s: this FMU has no such variables (%g)", (double)n, what);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Integer value[])
{ (void)vr; (void)value; return no_variables((fj_fmu *)c, n, "fmi2GetInteger"); }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Boolean value[])
{ (void)vr; (void)value; return no_variables((fj_fmu *)c, n, "fmi2GetBoolean"); }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                         fmi2String value[])
{ (void)vr; (void)value; return no_variables((fj_fmu *)c, n, "fmi2GetString"); }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          const fmi2Integer value[])
{ (void)vr; (void)value; return no_variables((fj_fmu *)c, n, "fmi2SetInteger"); }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          const fmi2Boolean value[])
{ (void)vr; (void)value; return no_variables((fj_fmu *)c, n, "fmi2SetBoolean"); }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                         const fmi2String value[])
{ (void)vr; (void)value; return no_variables((fj_fmu *)c, n, "fmi2SetString"); }

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    fj_fmu *m = (fj_fmu *)c;
#if FJ_FMU_KIND == 2
    (void)state;
    return fail(m, "%s is not supported by the closed-loop FMU (%g)", 0, "fmi2GetFMUstate");
#else
    fj_fmu_saved *s = (fj_fmu_saved *)(*state != NULL ? *state : calloc(1, sizeof *s));
    if (s == NULL) return fail(m, "%s: out of memory (%g)", 0, "fmi2GetFMUstate");
    memcpy(s->r, m->r, sizeof m->r);
    memcpy(s->filt, m->filt, sizeof m->filt);
    memcpy(s->x, m->x, sizeof m->x);
    s->t = m->t; s->k = m->k; s->heads[0] = m->heads[0]; s->heads[1] = m->heads[1];
    if (s->work_size != m->work_size) {
        free(s->work);
        s->work = m->work_size ? (fj_real *)malloc((size_t)m->work_size * sizeof(fj_real)) : NULL;
        s->work_size = m->work_size;
        if (m->work_size && s->work == NULL) return fail(m, "%s: out of memory (%g)", 0,
                                                         "fmi2GetFMUstate");
    }
    if (m->work_size) memcpy(s->work, m->work, (size_t)m->work_size * sizeof(fj_real));
    *state = s;
    return fmi2OK;
#endif
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state)
{
    fj_fmu *m = (fj_fmu *)c;
    fj_fmu_saved *s = (fj_fmu_saved *)state;
    if (FJ_FMU_KIND == 2 || s == NULL || s->work_size != m->work_size)
        return fail(m, "%s: not a state of this instance (%g)", 0, "fmi2SetFMUstate");
    memcpy(m->r, s->r, sizeof m->r);
    memcpy(m->filt, s->filt, sizeof m->filt);
    memcpy(m->x, s->x, sizeof m->x);
    m->t = s->t; m->k = s->k; m->heads[0] = s->heads[0]; m->heads[1] = s->heads[1];
    if (m->work_size) memcpy(m->work, s->work, (size_t)m->work_size * sizeof(fj_real));
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    (void)c;
    if (state != NULL && *state != NULL) {
        free(((fj_fmu_saved *)*state)->work);
        free(*state);
        *state = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size)
{ (void)s; (void)size; return fail((fj_fmu *)c, "%s is not supported (%g)", 0, "serialization"); }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size)
{ (void)s; (void)b; (void)size; return fail((fj_fmu *)c, "%s is not supported (%g)", 0,
                                            "serialization"); }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size,
                                   fmi2FMUstate *s)
{ (void)s; (void)b; (void)size; return fail((fj_fmu *)c, "%s is not supported (%g)", 0,
                                            "serialization"); }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz,
                                        const fmi2Real du[], fmi2Real dz[])
{ (void)u; (void)nu; (void)z; (void)nz; (void)du; (void)dz;
  return fail((fj_fmu *)c, "%s is not supported (%g)", 0, "fmi2GetDirectionalDerivative"); }

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real value[])
{ (void)vr; (void)n; (void)order; (void)value;
  return fail((fj_fmu *)c, "%s is not supported (%g)", 0, "fmi2SetRealInputDerivatives"); }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real value[])
{ (void)vr; (void)n; (void)order; (void)value;
  return fail((fj_fmu *)c, "%s is not supported (%g)", 0, "fmi2GetRealOutputDerivatives"); }

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior)
{
    fj_fmu *m = (fj_fmu *)c;
    fmi2Status s;
    (void)no_prior;
    if (!m->initialized || m->failed)
        return fail(m, "%s: not initialized, or an earlier call failed (t = %g s)", t,
                    "fmi2DoStep");
    if (!(h > 0)) return fail(m, "%s: the communication step must be positive (%g)", h,
                              "fmi2DoStep");
    s = step(m, h);
    if (s != fmi2OK) {
        m->failed = 1;
        return s;
    }
    m->t = t + h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2OK; }

static fmi2Status status_none(fj_fmu *m) { return fail(m, "%s: no asynchronous steps (%g)", 0,
                                                       "fmi2GetStatus"); }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *v)
{ (void)s; (void)v; return status_none((fj_fmu *)c); }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *v)
{
    fj_fmu *m = (fj_fmu *)c;
    if (s == fmi2LastSuccessfulTime) { *v = m->t; return fmi2OK; }
    return status_none(m);
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *v)
{ (void)s; (void)v; return status_none((fj_fmu *)c); }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v)
{ (void)s; (void)v; return status_none((fj_fmu *)c); }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *v)
{ (void)s; (void)v; return status_none((fj_fmu *)c); }

/* For the consistency test: the variables as the C side knows them. */
int fj_fmu_variable_count(void) { return FJ_FMU_NV; }
const char *fj_fmu_variable_name(int vr) { return vr >= 0 && vr < FJ_FMU_NV ? fj_fmu_names[vr]
                                                                            : NULL; }
int fj_fmu_variable_causality(int vr) { return fj_fmu_causality[vr]; }
double fj_fmu_variable_start(int vr) { return fj_fmu_start[vr]; }
