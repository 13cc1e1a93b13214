// Prop. 1/2 for diagonal Gaussians, fused (the math is in projection_layers/entropy.py):
//   s = (c - sum_j lam_j) / d,  s <- max(s, 0) unless equality,  std_j = exp(lam_j + s),
//   c = bound - offset (offset = d/2 log(2 pi e)); bound per row, or one scalar for all rows
// backward, with v_j = g_j std_j:  dlam_j = v_j - mean_j(v) where the shift is active, else v_j.
#include <ATen/ATen.h>

#include "layout.h"
#include "vmath.h"

namespace projection_layers {

std::vector<at::Tensor> entropy_diag_forward(const at::Tensor& lam, const at::Tensor& bound,
                                             double bound_scalar, double offset, bool equality) {
  const int64_t rows = lam.size(0), d = lam.size(1);
  auto std_out = at::empty_like(lam);
  auto active = at::empty({rows}, lam.options());
  AT_DISPATCH_FLOATING_TYPES(lam.scalar_type(), "entropy_diag_forward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T* Lam = lam.data_ptr<T>();
    const bool per_row = bound.numel() > 0;
    const T* C = per_row ? bound.data_ptr<T>() : nullptr;
    const V c_all(static_cast<T>(bound_scalar - offset)), off(static_cast<T>(offset));
    T* S = std_out.data_ptr<T>();
    T* A = active.data_ptr<T>();
    const V inv_d(T(1) / T(d)), zero(0), one(1);
    for_each_row_block<T>(rows, d, 1, [&](auto& L, T* scratch) {
      T* x = L.buf(scratch, 0);
      L.load(Lam, x);
      V sum = zero;
      for (int64_t j = 0; j < L.cols(); ++j) sum = sum + L.keep(j, L.col(x, j), T(0));
      const V c = per_row ? L.row(C) - off : c_all;
      V shift = (c - L.sum(sum)) * inv_d;
      const V on = equality ? all_true<T>() : (shift > zero);
      shift = select(on, shift, zero);
      if (L.natural()) {  // the exp on the tensor's own layout: no transpose back
        for (int64_t k = 0; k < d; ++k)
          fast_exp(V::loadu(L.natural_ptr(Lam, k)) + L.spread(shift, k)).store(L.natural_ptr(S, k));
      } else {
        for (int64_t j = 0; j < L.cols(); ++j) L.set_col(x, j, fast_exp(L.col(x, j) + shift));
        L.store(x, S);
      }
      L.put_row(select(on, one, zero), A);
    });
  });
  return {std_out, active};
}

at::Tensor entropy_diag_backward(const at::Tensor& grad, const at::Tensor& std_out,
                                 const at::Tensor& active) {
  const int64_t rows = std_out.size(0), d = std_out.size(1);
  auto g_lam = at::empty_like(std_out);
  AT_DISPATCH_FLOATING_TYPES(std_out.scalar_type(), "entropy_diag_backward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T* G = grad.data_ptr<T>();
    const T* S = std_out.data_ptr<T>();
    const T* A = active.data_ptr<T>();
    T* O = g_lam.data_ptr<T>();
    const V inv_d(T(1) / T(d));
    constexpr int64_t W = lanes<T>();
    for_each_row_block<T>(rows, d, 2, [&](auto& L, T* scratch) {
      T* g = L.buf(scratch, 0);
      T* s = L.buf(scratch, 1);
      if (L.natural()) {  // v on the tensor's layout, its row sums from scratch (sum_cols)
        for (int64_t k = 0; k < d; ++k)
          (V::loadu(L.natural_ptr(G, k)) * V::loadu(L.natural_ptr(S, k))).store(g + k * W);
        const V mean = L.sum_cols(g) * inv_d * L.row(A);
        for (int64_t k = 0; k < d; ++k)
          (V::loadu(g + k * W) - L.spread(mean, k)).store(L.natural_ptr(O, k));
        return;
      }
      L.load(G, g);
      L.load(S, s);
      V sum(0);
      for (int64_t j = 0; j < L.cols(); ++j) {
        const V v = L.col(g, j) * L.col(s, j);
        L.set_col(g, j, v);
        sum = sum + L.keep(j, v, T(0));
      }
      const V mean = L.sum(sum) * inv_d * L.row(A);
      for (int64_t j = 0; j < L.cols(); ++j) L.set_col(g, j, L.col(g, j) - mean);
      L.store(g, O);
    });
  });
  return g_lam;
}

}  // namespace projection_layers
