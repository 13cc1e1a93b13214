// Vector math the kernels need beyond at::vec: exp and expm1 of one argument together.
#pragma once

#include <ATen/cpu/vec/vec.h>

#include <array>

namespace projection_layers {

// exp(t) and expm1(t) from one exp: expm1 = exp - 1 where |t| >= ln(2)/2 (the subtraction then
// loses at most a factor 1 / (1 - e^{-ln2/2}) ~ 3.4 of exp's 1-ulp error), and its Taylor
// polynomial where |t| < ln(2)/2 (truncation below half an ulp: through t^8/8! for float,
// t^13/13! for double). At about a third of the cost of exp and at::vec's Sleef expm1 together.
template <typename T>
inline void exp_expm1(const at::vec::Vectorized<T>& t, at::vec::Vectorized<T>& e,
                      at::vec::Vectorized<T>& x) {
  using V = at::vec::Vectorized<T>;
  constexpr int kTerms = sizeof(T) == 4 ? 8 : 13;  // highest power of t
  e = t.exp();
  // Horner on 1/k!: p = 1/2! + t (1/3! + t (...)), expm1 = t + t^2 p
  constexpr auto inv_fact = [] {
    std::array<T, kTerms + 1> c{};
    double f = 1.0;
    for (int k = 0; k <= kTerms; ++k) c[k] = static_cast<T>(1.0 / (f *= (k > 0 ? k : 1)));
    return c;
  }();
  V p(inv_fact[kTerms]);
  for (int k = kTerms - 1; k >= 2; --k) p = at::vec::fmadd(p, t, V(inv_fact[k]));
  const V poly = at::vec::fmadd(t * t, p, t);
  x = V::blendv(e - V(T(1)), poly, t.abs() < V(T(0.34657359027997264)));
}

}  // namespace projection_layers
