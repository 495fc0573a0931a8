/* <math.h> for the freestanding fracjoint embed build: exactly the functions the target's
 * compiler runtime (zig's compiler_rt) provides, in double and float. pow, atan2, tanh,
 * hypot and the rest are left out on purpose: code that calls them does not compile. */
#ifndef FJE_MATH_H
#define FJE_MATH_H

#define FJE_MATH_1(name) double name(double); float name##f(float);
#define FJE_MATH_2(name) double name(double, double); float name##f(float, float);

FJE_MATH_1(sin) FJE_MATH_1(cos) FJE_MATH_1(tan) FJE_MATH_1(exp) FJE_MATH_1(exp2)
FJE_MATH_1(log) FJE_MATH_1(log2) FJE_MATH_1(log10) FJE_MATH_1(fabs) FJE_MATH_1(floor)
FJE_MATH_1(ceil) FJE_MATH_1(trunc) FJE_MATH_1(round) FJE_MATH_1(sqrt)
FJE_MATH_2(fmod) FJE_MATH_2(fmax) FJE_MATH_2(fmin)
double fma(double, double, double);
float fmaf(float, float, float);

#undef FJE_MATH_1
#undef FJE_MATH_2

#endif
