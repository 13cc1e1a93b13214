// Vector math the kernels need beyond at::vec: inline exp and log cheaper than at::vec's (Sleef)
// with AVX-512, and exp and expm1 of one argument together.
#pragma once

#include <ATen/cpu/vec/vec.h>

#include <array>
#include <limits>

namespace projection_layers {

// Forced inlining (fast_log): left to itself GCC calls it out of line from the KL forward, and
// a call spills every live vector register around it
#if defined(__GNUC__)
#define PL_ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define PL_ALWAYS_INLINE inline
#endif

// 1/k! for k = 0..N (computed in double: 13! is exact there), Taylor coefficients of exp
template <typename T, int N>
constexpr std::array<T, N + 1> inverse_factorials() {
  std::array<T, N + 1> c{};
  double f = 1.0;
  for (int k = 0; k <= N; ++k) c[k] = static_cast<T>(1.0 / (f *= (k > 0 ? k : 1)));
  return c;
}

// exp(x) within 1 ulp, inline (at::vec's Sleef exp is a call, around which the compiler spills
// every live vector register) with AVX-512: n = round(x log2 e), r = x - n ln 2 (two parts),
// Taylor polynomial of e^r on |r| <= ln(2)/2 (through r^7 for float, r^13 for double: truncation
// below half an ulp), then scalef(p, n) = p 2^n, which handles overflow and denormal results.
// x is clamped first (NaN kept): exp(-inf) = 0, exp(inf) = inf. Other instruction sets use
// at::vec's exp.
template <typename T>
inline at::vec::Vectorized<T> fast_exp(const at::vec::Vectorized<T>& x) {
#if defined(CPU_CAPABILITY_AVX512)
  using V = at::vec::Vectorized<T>;
  using at::vec::fmadd;
  constexpr bool kFloat = sizeof(T) == 4;
  constexpr int kTerms = kFloat ? 7 : 13;
  constexpr auto inv_fact = inverse_factorials<T, kTerms>();
  const V lo(kFloat ? T(-104) : T(-746)), hi(kFloat ? T(89) : T(710));
  V n, xc, r;
  if constexpr (kFloat) {
    xc = _mm512_min_ps(_mm512_max_ps(x, lo), hi);
    n = _mm512_roundscale_ps(xc * V(T(1.4426950408889634)),
                             _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    r = fmadd(n, V(T(-6.93145752e-1)), xc);  // ln 2 = 6.93145752e-1 + 1.42860677e-6
    r = fmadd(n, V(T(-1.42860677e-6)), r);
  } else {
    xc = _mm512_min_pd(_mm512_max_pd(x, lo), hi);
    n = _mm512_roundscale_pd(xc * V(T(1.4426950408889634)),
                             _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    r = fmadd(n, V(T(-6.93147180369123816490e-01)), xc);
    r = fmadd(n, V(T(-1.90821492927058770002e-10)), r);
  }
  V p(inv_fact[kTerms]);
  for (int k = kTerms - 1; k >= 0; --k) p = fmadd(p, r, V(inv_fact[k]));
  V out;
  if constexpr (kFloat) {
    out = _mm512_scalef_ps(p, n);
  } else {
    out = _mm512_scalef_pd(p, n);
  }
  return V::blendv(out, x, x != x);  // NaN in, NaN out
#else
  return x.exp();
#endif
}

// exp(t) and expm1(t) from one exp: expm1 = exp - 1 where |t| >= ln(2)/2 (the subtraction then
// loses at most a factor 1 / (1 - e^{-ln2/2}) ~ 3.4 of exp's 1-ulp error), and its Taylor
// polynomial where |t| < ln(2)/2 (truncation below half an ulp: through t^8/8! for float,
// t^13/13! for double). At about a third of the cost of exp and at::vec's Sleef expm1 together.
template <typename T>
inline void exp_expm1(const at::vec::Vectorized<T>& t, at::vec::Vectorized<T>& e,
                      at::vec::Vectorized<T>& x) {
  using V = at::vec::Vectorized<T>;
  constexpr int kTerms = sizeof(T) == 4 ? 8 : 13;  // highest power of t
  e = fast_exp(t);
  // Horner on 1/k!: p = 1/2! + t (1/3! + t (...)), expm1 = t + t^2 p
  constexpr auto inv_fact = inverse_factorials<T, kTerms>();
  V p(inv_fact[kTerms]);
  for (int k = kTerms - 1; k >= 2; --k) p = at::vec::fmadd(p, t, V(inv_fact[k]));
  const V poly = at::vec::fmadd(t * t, p, t);
  x = V::blendv(e - V(T(1)), poly, t.abs() < V(T(0.34657359027997264)));
}

// log(x) within 1 ulp, cheaper than at::vec's (Sleef) with AVX-512: x = m 2^k with m in
// [sqrt(1/2), sqrt(2)) from getmant/getexp (denormals included), then fdlibm's log1p(f = m - 1)
// and k ln 2 in two parts. log(0) = -inf, log(inf) = inf, log(x < 0) = log(NaN) = NaN. Other
// instruction sets use at::vec's log. (Cephes' division-free polynomial measured 3x slower here.)
template <typename T>
PL_ALWAYS_INLINE at::vec::Vectorized<T> fast_log(const at::vec::Vectorized<T>& x) {
#if defined(CPU_CAPABILITY_AVX512)
  using V = at::vec::Vectorized<T>;
  constexpr bool kFloat = sizeof(T) == 4;
  const V one(T(1)), half(T(0.5)), sqrt2(T(1.4142135623730951));
  V m, k;
  if constexpr (kFloat) {
    m = _mm512_getmant_ps(x, _MM_MANT_NORM_1_2, _MM_MANT_SIGN_nan);
    k = _mm512_getexp_ps(x);
  } else {
    m = _mm512_getmant_pd(x, _MM_MANT_NORM_1_2, _MM_MANT_SIGN_nan);
    k = _mm512_getexp_pd(x);
  }
  const V big = m >= sqrt2;  // exact: halving m and adding 1 to k
  m = V::blendv(m, m * half, big);
  k = V::blendv(k, k + one, big);
  // fdlibm: s = f / (2 + f), log1p(f) = f - f^2/2 + s (f^2/2 + R(s^2))
  const V f = m - one;
  const V s = f / (V(T(2)) + f), z = s * s, w = z * z;
  using at::vec::fmadd;
  V r;
  if constexpr (kFloat) {  // FreeBSD e_logf.c
    r = w * fmadd(w, V(T(0.24279078841)), V(T(0.40000972152))) +
        z * fmadd(w, V(T(0.28498786688)), V(T(0.66666662693)));
  } else {  // fdlibm e_log.c
    const V t1 =
        w * fmadd(w, fmadd(w, V(1.531383769920937332e-01), V(2.222219843214978396e-01)),
                  V(3.999999999940941908e-01));
    const V t2 =
        z * fmadd(w,
                  fmadd(w, fmadd(w, V(1.479819860511658591e-01), V(1.818357216161805012e-01)),
                        V(2.857142874366239149e-01)),
                  V(6.666666666666735130e-01));
    r = t1 + t2;
  }
  const V ln2_hi(kFloat ? T(6.9313812256e-01) : T(6.93147180369123816490e-01));
  const V ln2_lo(kFloat ? T(9.0580006145e-06) : T(1.90821492927058770002e-10));
  const V hfsq = half * f * f;
  V out = k * ln2_hi - ((hfsq - fmadd(s, hfsq + r, k * ln2_lo)) - f);
  const V inf(std::numeric_limits<T>::infinity());
  out = V::blendv(out, V(-std::numeric_limits<T>::infinity()), x == V(T(0)));
  out = V::blendv(out, inf, x == inf);
  return out;  // x < 0 or NaN: getmant gave NaN, and NaN propagates
#else
  return x.log();
#endif
}

}  // namespace projection_layers
