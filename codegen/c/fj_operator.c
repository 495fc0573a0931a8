/* Sampled fractional operators: see fj_operator.h. */
#include <math.h>

#include "fj_operator.h"

#define FJ_PI 3.14159265358979323846

/* The kinds compiled in: all, unless FJ_KINDS (a mask of 1 << kind) names fewer; an
 * embedded build keeps its own kind only, and the compiler drops the others as dead code. */
#ifndef FJ_KINDS
#define FJ_KINDS 0xF
#endif
#define FJ_HAS(kind) ((FJ_KINDS >> (kind)) & 1)

/* The FFT twiddles' cosine and sine: the C library's, unless the build brings its own (the
 * embedded build does, so that the target and the host compute the same bits). */
#ifndef FJ_COS
#define FJ_COS cos
#define FJ_SIN sin
#endif

/* ---- FJ_GL_FULL: block convolution ------------------------------------------------------
 * Sample k's history is acc[k] + sum_{base <= i < k} c_{k-i} u_i with base = k rounded down
 * to a multiple of B. When sample m-1 arrives and S = (lowest set bit of m) >= B, the square
 * of columns [m-S, m) and rows [m, m+S) is added to acc: a cyclic convolution of length 2S
 * of the last S inputs (zero-padded) with c_0..c_{2S-1}, of which outputs S..2S-1 are exact.
 * Squares of every level tile the strictly lower triangle exactly once.
 * FFTs: radix 2, split real/imaginary arrays; forward by decimation in frequency (natural
 * order in, bit-reversed out), inverse by decimation in time (bit-reversed in, natural out),
 * so no permutation is ever done; spectra are stored bit-reversed, scaled by 1/(2S). Two
 * channels share one complex FFT (real part, imaginary part): the kernel is real. */

/* Twiddles of every length m = 2, 4, .., M: w_m^j = exp(-2 pi i j / m) for j < m/2 at
 * offset m/2 - 1 of (r, i), and w_m^(3j) for j < m/4 at offset m/4 - 1 of (r3, i3). */
typedef struct {
    fj_real *r, *i, *r3, *i3;
} twiddles;

typedef struct {
    long n, block, smax, fft;              /* samples, B, largest square, largest FFT length */
    twiddles tw;
    fj_real *spec, *u, *acc, *scr, *sci, *rev;  /* rev: c_B .. c_0 */
} gl_full;

/* Reals between arrays, so that the real and imaginary parts of the same index do not share
 * a cache set (their arrays have power-of-two lengths). */
#define FJ_PAD 40L

static long gl_full_levels(long n, long block, long *smax)
{
    long s = 0, size = block, spectra = 0;
    while (size <= n - 1) {
        s = size;
        spectra += 4 * size + 2 * FJ_PAD;  /* 2S complex per level, split */
        size *= 2;
    }
    *smax = s;
    return spectra;
}

/* Reals of memory: twiddles (3 M), spectra, inputs and future terms (2 n per channel),
 * scratch (2 M), the first B + 1 weights reversed, padding. */
static long gl_full_size(const fj_operator *op, int channels)
{
    long smax, n = (long)op->rows + 1, spectra = gl_full_levels(n, op->terms, &smax);
    return 10 * smax + 5 * FJ_PAD + spectra + 2L * channels * n + op->terms + 1;
}

/* The spectrum of level s: real part, imaginary part FJ_PAD + 2s further. */
static fj_real *gl_full_spectrum(const gl_full *g, long s)
{
    fj_real *re = g->spec;
    long size;
    for (size = g->block; size < s; size *= 2) re += 4 * size + 2 * FJ_PAD;
    return re;
}

static void gl_full_layout(const fj_operator *op, const fj_real *mem, int channels,
                           gl_full *g)
{
    long spectra;
    g->n = (long)op->rows + 1;
    g->block = op->terms;
    spectra = gl_full_levels(g->n, g->block, &g->smax);
    g->fft = 2 * g->smax;
    g->tw.r = (fj_real *)mem;  /* const only for the history, which writes nothing */
    g->tw.i = g->tw.r + g->fft + FJ_PAD;
    g->tw.r3 = g->tw.i + g->fft + FJ_PAD;
    g->tw.i3 = g->tw.r3 + g->fft / 2 + FJ_PAD;
    g->spec = g->tw.i3 + g->fft / 2 + FJ_PAD;
    g->u = g->spec + spectra;
    g->acc = g->u + (long)channels * g->n;
    g->scr = g->acc + (long)channels * g->n;
    g->sci = g->scr + g->fft + FJ_PAD;
    g->rev = g->sci + g->fft;
}

/* sum_t a[t] b[t] with four partial sums (no dependency chain through one accumulator). */
static fj_real dot(const fj_real *a, const fj_real *b, long n)
{
    fj_real s0 = 0, s1 = 0, s2 = 0, s3 = 0;
    long t;
    for (t = 0; t + 3 < n; t += 4) {
        s0 += a[t] * b[t];
        s1 += a[t + 1] * b[t + 1];
        s2 += a[t + 2] * b[t + 2];
        s3 += a[t + 3] * b[t + 3];
    }
    for (; t < n; ++t) s0 += a[t] * b[t];
    return (s0 + s1) + (s2 + s3);
}

static void fft_twiddles(long M, const twiddles *tw)
{
    long m, j;
    for (j = 0; j < M / 2; ++j) {
        double a = -2.0 * FJ_PI * (double)j / (double)M;
        tw->r[M / 2 - 1 + j] = (fj_real)FJ_COS(a);
        tw->i[M / 2 - 1 + j] = (fj_real)FJ_SIN(a);
    }
    for (j = 0; j < M / 4; ++j) {
        double a = -6.0 * FJ_PI * (double)j / (double)M;
        tw->r3[M / 4 - 1 + j] = (fj_real)FJ_COS(a);
        tw->i3[M / 4 - 1 + j] = (fj_real)FJ_SIN(a);
    }
    for (m = M / 2; m >= 2; m /= 2) {  /* each shorter table is every other entry of the next */
        for (j = 0; j < m / 2; ++j) {
            tw->r[m / 2 - 1 + j] = tw->r[m - 1 + 2 * j];
            tw->i[m / 2 - 1 + j] = tw->i[m - 1 + 2 * j];
        }
        for (j = 0; j < m / 4; ++j) {
            tw->r3[m / 4 - 1 + j] = tw->r3[m / 2 - 1 + 2 * j];
            tw->i3[m / 4 - 1 + j] = tw->i3[m / 2 - 1 + 2 * j];
        }
    }
}

/* The length-2 butterflies of adjacent pairs (twiddle 1): the same in both directions. */
static void butterflies2(long M, fj_real *xr, fj_real *xi)
{
    long b;
    for (b = 0; b < M; b += 2) {
        fj_real ar = xr[b], ai = xi[b];
        xr[b] = ar + xr[b + 1];
        xi[b] = ai + xi[b + 1];
        xr[b + 1] = ar - xr[b + 1];
        xi[b + 1] = ai - xi[b + 1];
    }
}

/* Stages m and m/2 of decimation in frequency together: a radix-4 butterfly (three complex
 * products) with its outputs in the bit-reversed places of two radix-2 stages; m = 2 alone. */
static void dif_stages(long M, long m, fj_real *xr, fj_real *xi, const twiddles *tw)
{
    long q = m / 4, b, j;
    const fj_real *w1r = tw->r + m / 2 - 1, *w1i = tw->i + m / 2 - 1;  /* w_m^j */
    const fj_real *w2r = tw->r + q - 1, *w2i = tw->i + q - 1;          /* w_m^2j */
    const fj_real *w3r = tw->r3 + q - 1, *w3i = tw->i3 + q - 1;        /* w_m^3j */
    if (m == 2) {
        butterflies2(M, xr, xi);
        return;
    }
    for (b = 0; b < M; b += m) {
        fj_real *r = xr + b, *i = xi + b;
        for (j = 0; j < q; ++j) {
            fj_real a0r = r[j], a0i = i[j], a1r = r[j + q], a1i = i[j + q];
            fj_real a2r = r[j + 2 * q], a2i = i[j + 2 * q], a3r = r[j + 3 * q], a3i = i[j + 3 * q];
            fj_real s0r = a0r + a2r, s0i = a0i + a2i, s1r = a1r + a3r, s1i = a1i + a3i;
            fj_real tr = a0r - a2r, ti = a0i - a2i, ur = a1r - a3r, ui = a1i - a3i;
            fj_real pr = s0r - s1r, pi = s0i - s1i;
            fj_real er = tr + ui, ei = ti - ur, fr = tr - ui, fi = ti + ur;  /* t -/+ i u */
            r[j] = s0r + s1r;
            i[j] = s0i + s1i;
            r[j + q] = pr * w2r[j] - pi * w2i[j];
            i[j + q] = pr * w2i[j] + pi * w2r[j];
            r[j + 2 * q] = er * w1r[j] - ei * w1i[j];
            i[j + 2 * q] = er * w1i[j] + ei * w1r[j];
            r[j + 3 * q] = fr * w3r[j] - fi * w3i[j];
            i[j + 3 * q] = fr * w3i[j] + fi * w3r[j];
        }
    }
}

/* Stages M, M/2, .., 2 of a block of length M: breadth first up to FJ_FFT_LEAF points, and
 * depth first above (two stages over the block, then each quarter), which keeps the work
 * of long transforms in cache. */
#define FJ_FFT_LEAF 4096L

static void dif_block(long M, fj_real *xr, fj_real *xi, const twiddles *tw)
{
    long m, k;
    if (M > FJ_FFT_LEAF) {
        dif_stages(M, M, xr, xi, tw);
        for (k = 0; k < 4; ++k) dif_block(M / 4, xr + k * (M / 4), xi + k * (M / 4), tw);
        return;
    }
    for (m = M; m >= 4; m /= 4) dif_stages(M, m, xr, xi, tw);
    if (m == 2) dif_stages(M, 2, xr, xi, tw);
}

/* Forward DFT of length M in place, bit-reversed out; `upper_zero`: x[M/2..M-1] are zero
 * (and are not read). */
static void fft_forward(long M, fj_real *xr, fj_real *xi, const twiddles *tw, int upper_zero)
{
    long j, half = M / 2;
    if (!upper_zero || M < 2) {
        dif_block(M, xr, xi, tw);
        return;
    }
    {   /* first stage: the lower half passes, the upper is it times w_M^j */
        const fj_real *wr = tw->r + half - 1, *wi = tw->i + half - 1;
        for (j = 0; j < half; ++j) {
            xr[j + half] = xr[j] * wr[j] - xi[j] * wi[j];
            xi[j + half] = xr[j] * wi[j] + xi[j] * wr[j];
        }
    }
    dif_block(half, xr, xi, tw);
    dif_block(half, xr + half, xi + half, tw);
}

/* Stages m/2 and m of decimation in time together, conjugate twiddles (the inverse): the
 * radix-4 butterfly transposed; `upper`: form the upper half of each block only. */
static void dit_stages(long M, long m, fj_real *xr, fj_real *xi, const twiddles *tw, int upper)
{
    long q = m / 4, b, j;
    const fj_real *w1r = tw->r + m / 2 - 1, *w1i = tw->i + m / 2 - 1;  /* w_m^j */
    const fj_real *w2r = tw->r + q - 1, *w2i = tw->i + q - 1;          /* w_m^2j */
    const fj_real *w3r = tw->r3 + q - 1, *w3i = tw->i3 + q - 1;        /* w_m^3j */
    for (b = 0; b < M; b += m) {
        fj_real *r = xr + b, *i = xi + b;
        for (j = 0; j < q; ++j) {
            fj_real ar = r[j], ai = i[j];
            fj_real br = r[j + q] * w2r[j] + i[j + q] * w2i[j];      /* times conj(w) */
            fj_real bi = i[j + q] * w2r[j] - r[j + q] * w2i[j];
            fj_real cr = r[j + 2 * q] * w1r[j] + i[j + 2 * q] * w1i[j];
            fj_real ci = i[j + 2 * q] * w1r[j] - r[j + 2 * q] * w1i[j];
            fj_real dr = r[j + 3 * q] * w3r[j] + i[j + 3 * q] * w3i[j];
            fj_real di = i[j + 3 * q] * w3r[j] - r[j + 3 * q] * w3i[j];
            fj_real pr = ar + br, pi = ai + bi, mr = ar - br, mi = ai - bi;
            fj_real sr = cr + dr, si = ci + di, tr = cr - dr, ti = ci - di;
            if (!upper) {
                r[j] = pr + sr;
                i[j] = pi + si;
                r[j + q] = mr - ti;  /* (a - b) + i (c - d) */
                i[j + q] = mi + tr;
            }
            r[j + 2 * q] = pr - sr;
            i[j + 2 * q] = pi - si;
            r[j + 3 * q] = mr + ti;  /* (a - b) - i (c - d) */
            i[j + 3 * q] = mi - tr;
        }
    }
}

/* Stages 2, 4, .., M of a block of length M (`upper`: of its upper half only), the mirror
 * image of dif_block. */
static void dit_block(long M, fj_real *xr, fj_real *xi, const twiddles *tw, int upper)
{
    long m = 4, k, stages = 0, size;
    if (M > FJ_FFT_LEAF) {
        for (k = 0; k < 4; ++k) dit_block(M / 4, xr + k * (M / 4), xi + k * (M / 4), tw, 0);
        dit_stages(M, M, xr, xi, tw, upper);
        return;
    }
    for (size = M; size > 1; size /= 2) ++stages;
    if (stages % 2) {  /* an odd number of stages: stage 2 alone first */
        if (M == 2 && upper) {
            xr[1] = xr[0] - xr[1];
            xi[1] = xi[0] - xi[1];
            return;
        }
        butterflies2(M, xr, xi);
        m = 8;
    }
    for (; m <= M; m *= 4) dit_stages(M, m, xr, xi, tw, upper && m == M);
}

/* Inverse DFT (unscaled) of bit-reversed x in place; only outputs M/2..M-1 are formed. */
static void fft_inverse_upper(long M, fj_real *xr, fj_real *xi, const twiddles *tw)
{
    dit_block(M, xr, xi, tw, 1);
}

static void gl_full_reset(const fj_operator *op, fj_real *mem, int channels)
{
    gl_full g;
    long i, t, s, size = gl_full_size(op, channels);
    gl_full_layout(op, mem, channels, &g);
    for (i = 0; i < size; ++i) mem[i] = 0;
    for (t = 0; t <= g.block; ++t) g.rev[t] = g.block - t < g.n ? op->c[g.block - t] : 0;
    if (g.smax == 0) return;
    fft_twiddles(g.fft, &g.tw);
    for (s = g.block; s <= g.smax; s *= 2) {
        fj_real *re = gl_full_spectrum(&g, s), *im = re + 2 * s + FJ_PAD;
        for (t = 0; t < 2 * s; ++t) {
            re[t] = t < g.n ? op->c[t] / (fj_real)(2 * s) : 0;
            im[t] = 0;
        }
        fft_forward(2 * s, re, im, &g.tw, 0);
    }
}

static void gl_full_history(const fj_operator *op, const fj_real *mem, long k, int channels,
                            fj_real *hist)
{
    gl_full g;
    long base, d;
    int ch;
    gl_full_layout(op, mem, channels, &g);
    base = k - k % g.block;
    d = k - base;  /* sum_{base <= i < k} c_{k-i} u_i = sum_t c_{d-t} u_{base+t} */
    for (ch = 0; ch < channels; ++ch) {
        hist[ch] = g.acc[ch * g.n + k] + dot(g.rev + g.block - d, g.u + ch * g.n + base, d);
    }
}

/* The square of columns [m-S, m), rows [m, m+S), for channels ch and ch+1 (if `pair`). */
static void gl_full_square(const gl_full *g, long m, long s, int ch, int pair)
{
    const fj_real *kr = gl_full_spectrum(g, s), *ki = kr + 2 * s + FJ_PAD;
    const fj_real *u0 = g->u + ch * g->n + (m - s), *u1 = u0 + g->n;
    fj_real *acc0 = g->acc + ch * g->n + m, *acc1 = acc0 + g->n;
    long t, rows = m + s <= g->n ? s : g->n - m, M = 2 * s;
    for (t = 0; t < s; ++t) {
        g->scr[t] = u0[t];
        g->sci[t] = pair ? u1[t] : 0;
    }
    fft_forward(M, g->scr, g->sci, &g->tw, 1);
    for (t = 0; t < M; ++t) {
        fj_real re = g->scr[t] * kr[t] - g->sci[t] * ki[t];
        g->sci[t] = g->scr[t] * ki[t] + g->sci[t] * kr[t];
        g->scr[t] = re;
    }
    fft_inverse_upper(M, g->scr, g->sci, &g->tw);
    for (t = 0; t < rows; ++t) acc0[t] += g->scr[s + t];
    if (pair) {
        for (t = 0; t < rows; ++t) acc1[t] += g->sci[s + t];
    }
}

static void gl_full_update(const fj_operator *op, fj_real *mem, long *head, int channels,
                           const fj_real *u)
{
    gl_full g;
    long k = *head, m = k + 1, s = m & -m;
    int ch;
    gl_full_layout(op, mem, channels, &g);
    for (ch = 0; ch < channels; ++ch) g.u[ch * g.n + k] = u[ch];
    *head = m;
    if (s < g.block || m >= g.n) return;
    for (ch = 0; ch < channels; ch += 2) gl_full_square(&g, m, s, ch, ch + 1 < channels);
}

/* ---- the other kinds ----------------------------------------------------------------- */

long fj_operator_memory_size(const fj_operator *op, int channels)
{
    switch (op->kind) {
    case FJ_GL_FULL:
        return FJ_HAS(FJ_GL_FULL) ? gl_full_size(op, channels) : 0;
    case FJ_GL_SOE:
        return ((long)op->rows + op->terms) * channels;
    default:  /* FJ_GL: the ring; FJ_FILTER: the states */
        return (long)op->rows * channels;
    }
}

void fj_operator_reset(const fj_operator *op, fj_real *mem, long *head, int channels)
{
    long i, size = fj_operator_memory_size(op, channels);
    *head = 0;
    if (FJ_HAS(FJ_GL_FULL) && op->kind == FJ_GL_FULL) {
        gl_full_reset(op, mem, channels);
        return;
    }
    for (i = 0; i < size; ++i) mem[i] = 0;
}

fj_real fj_operator_gain(const fj_operator *op)
{
    if (op->kind != FJ_FILTER) return op->c[0];
    return op->c[3L * op->rows];  /* d */
}

/* c_j weighs the input j steps back: the newest sits at `head`, older ones at head-1 .. 0
 * and then wrap round from r-1 down to head+1 (ring buffer of r inputs). */
static fj_real ring_sum(const fj_real *c, const fj_real *m, long r, long head)
{
    fj_real sum = 0;
    long j;
    for (j = head; j >= 0; --j) sum += c[1 + head - j] * m[j];
    for (j = r - 1; j > head; --j) sum += c[1 + head + r - j] * m[j];
    return sum;
}

void fj_operator_history(const fj_operator *op, const fj_real *mem, long head, int channels,
                         fj_real *hist)
{
    long r = op->rows, j;
    int ch;
    if (FJ_HAS(FJ_GL_FULL) && op->kind == FJ_GL_FULL) {
        gl_full_history(op, mem, head, channels, hist);
        return;
    }
    for (ch = 0; ch < channels; ++ch) {
        if (FJ_HAS(FJ_GL) && op->kind == FJ_GL) {
            hist[ch] = ring_sum(op->c, mem + ch * r, r, head);
        } else if (FJ_HAS(FJ_GL_SOE) && op->kind == FJ_GL_SOE) {
            long M = op->terms;
            const fj_real *m = mem + ch * (r + M), *b = op->c + r + 1 + M;
            hist[ch] = ring_sum(op->c, m, r, head) + dot(b, m + r, M);
        } else if (FJ_HAS(FJ_FILTER)) {
            const fj_real *C = op->c + 2 * r, *m = mem + ch * r;
            fj_real sum = 0;
            for (j = 0; j < r; ++j) sum += C[j] * m[j];
            hist[ch] = sum;
        }
    }
}

void fj_operator_update(const fj_operator *op, fj_real *mem, long *head, int channels,
                        const fj_real *u)
{
    long r = op->rows, i, j;
    int ch;
    if (FJ_HAS(FJ_GL_FULL) && op->kind == FJ_GL_FULL) {
        gl_full_update(op, mem, head, channels, u);
        return;
    }
    if (FJ_HAS(FJ_GL) && op->kind == FJ_GL) {
        *head = (*head + 1) % r;
        for (ch = 0; ch < channels; ++ch) mem[ch * r + *head] = u[ch];
        return;
    }
    if (FJ_HAS(FJ_GL_SOE) && op->kind == FJ_GL_SOE) {
        long M = op->terms, next = (*head + 1) % r;
        const fj_real *rate = op->c + r + 1;
        for (ch = 0; ch < channels; ++ch) {
            fj_real *m = mem + ch * (r + M), oldest = m[next];  /* u_{k+1-W} joins the tail */
            for (j = 0; j < M; ++j) m[r + j] = rate[j] * m[r + j] + oldest;
            m[next] = u[ch];
        }
        *head = next;
        return;
    }
    if (FJ_HAS(FJ_FILTER)) {  /* modal form: x_i += delta_i x_i + b_i u, as CasADi has it */
        const fj_real *delta = op->c, *B = op->c + r;
        for (ch = 0; ch < channels; ++ch) {
            fj_real *x = mem + ch * r;
            for (i = 0; i < r; ++i) x[i] = x[i] + (delta[i] * x[i] + B[i] * u[ch]);
        }
    }
}
