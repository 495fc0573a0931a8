/* Cosine and sine for the FFT twiddles of the embedded build (FJ_COS, FJ_SIN of
 * fj_operator.c): IEEE double arithmetic only, so the target and the host get the same
 * bits (their C libraries' cos and sin may differ in the last one). Accurate to about an
 * ulp for |a| <= 8: a = k pi/2 + r with |r| <= pi/4 (pi/2 in two parts, k pi/2 exact in the
 * first), then Taylor polynomials of r to r^17 and r^16 (truncation below 1e-17). */
#ifndef FJE_TRIG_C
#define FJE_TRIG_C

#define FJE_PIO2_HI 1.57079632673412561417e+00  /* 33 bits: k * HI is exact for |k| < 2^20 */
#define FJE_PIO2_LO 6.07710050650619224932e-11
#define FJE_2OPI 6.36619772367581382433e-01

static double fje_sin_kernel(double r)
{
    double r2 = r * r;
    double p = -1.0 / 355687428096000.0;      /* -1/17! */
    p = p * r2 + 1.0 / 1307674368000.0;       /* 1/15! */
    p = p * r2 - 1.0 / 6227020800.0;          /* -1/13! */
    p = p * r2 + 1.0 / 39916800.0;            /* 1/11! */
    p = p * r2 - 1.0 / 362880.0;              /* -1/9! */
    p = p * r2 + 1.0 / 5040.0;                /* 1/7! */
    p = p * r2 - 1.0 / 120.0;                 /* -1/5! */
    p = p * r2 + 1.0 / 6.0;                   /* 1/3! */
    return r - r * r2 * p;
}

static double fje_cos_kernel(double r)
{
    double r2 = r * r;
    double p = 1.0 / 20922789888000.0;        /* 1/16! */
    p = p * r2 - 1.0 / 87178291200.0;         /* -1/14! */
    p = p * r2 + 1.0 / 479001600.0;           /* 1/12! */
    p = p * r2 - 1.0 / 3628800.0;             /* -1/10! */
    p = p * r2 + 1.0 / 40320.0;               /* 1/8! */
    p = p * r2 - 1.0 / 720.0;                 /* -1/6! */
    p = p * r2 + 1.0 / 24.0;                  /* 1/4! */
    p = p * r2 - 0.5;                         /* -1/2! */
    return 1.0 + r2 * p;
}

/* sin (which = 0) or cos (which = 1) of a. */
static double fje_trig(double a, int which)
{
    double kf = a * FJE_2OPI, r;
    long k = (long)(kf < 0 ? kf - 0.5 : kf + 0.5);
    r = (a - (double)k * FJE_PIO2_HI) - (double)k * FJE_PIO2_LO;
    switch ((int)((k + which) & 3)) {  /* cos a = sin(a + pi/2) */
    case 0: return fje_sin_kernel(r);
    case 1: return fje_cos_kernel(r);
    case 2: return -fje_sin_kernel(r);
    default: return -fje_cos_kernel(r);
    }
}

static double fje_sin(double a)
{
    return fje_trig(a, 0);
}

static double fje_cos(double a)
{
    return fje_trig(a, 1);
}

#endif
