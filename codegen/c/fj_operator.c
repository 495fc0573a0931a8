/* Sampled fractional operators: see fj_operator.h. */
#include "fj_operator.h"

long fj_operator_memory_size(const fj_operator *op, int channels)
{
    /* a filter update needs a scratch copy of the states */
    return (long)op->rows * channels * (op->kind == FJ_FILTER ? 2 : 1);
}

void fj_operator_reset(const fj_operator *op, fj_real *mem, long *head, int channels)
{
    long i, size = fj_operator_memory_size(op, channels);
    for (i = 0; i < size; ++i) mem[i] = 0;
    *head = 0;
}

fj_real fj_operator_gain(const fj_operator *op)
{
    if (op->kind == FJ_GL) return op->c[0];
    return op->c[(long)op->rows * op->rows + 2L * op->rows];  /* D */
}

void fj_operator_history(const fj_operator *op, const fj_real *mem, long head, int channels,
                         fj_real *hist)
{
    long r = op->rows, j, ch;
    for (ch = 0; ch < channels; ++ch) {
        const fj_real *m = mem + ch * r;
        fj_real sum = 0;
        if (op->kind == FJ_GL) {
            /* c_j weighs the input j steps back: the newest sits at `head`, older ones at
             * head-1 .. 0 and then wrap round from r-1 down to head+1 (ring buffer) */
            const fj_real *c = op->c;
            for (j = head; j >= 0; --j) sum += c[1 + head - j] * m[j];
            for (j = r - 1; j > head; --j) sum += c[1 + head + r - j] * m[j];
        } else {
            const fj_real *C = op->c + r * r + r;
            for (j = 0; j < r; ++j) sum += C[j] * m[j];
        }
        hist[ch] = sum;
    }
}

void fj_operator_update(const fj_operator *op, fj_real *mem, long *head, int channels,
                        const fj_real *u)
{
    long r = op->rows, i, j, ch;
    if (op->kind == FJ_GL) {
        *head = (*head + 1) % r;
        for (ch = 0; ch < channels; ++ch) mem[ch * r + *head] = u[ch];
        return;
    }
    {
        const fj_real *A = op->c, *B = op->c + r * r;
        fj_real *scratch = mem + (long)channels * r;
        for (ch = 0; ch < channels; ++ch) {
            fj_real *x = mem + ch * r;
            for (i = 0; i < r; ++i) {
                fj_real sum = 0;  /* same summation order as CasADi: A x, then + B u */
                for (j = 0; j < r; ++j) sum += A[i * r + j] * x[j];
                scratch[i] = sum + B[i] * u[ch];
            }
            for (i = 0; i < r; ++i) x[i] = scratch[i];
        }
    }
}
