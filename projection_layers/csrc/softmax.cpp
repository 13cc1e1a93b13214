// Sec. 6 soft-max entropy projection, fused (the math is in projection_layers/softmax.py and
// the backward in projection_layers/_fast.py):
//   log p = log_softmax(z), H = -sum p log p, active = H < beta,
//   alpha = clamp((log n - beta) / (log n - H), 0, cap) where active, else 1,
//   out = log(alpha p + (1 - alpha) / n) where active, else log p.
// backward (g = dL/d out), with s = alpha p / pi (1 where inactive):
//   dH = [sum g s - alpha sum g (1 - s) / (1 - alpha)] / (log n - H) where active, else 0,
//   d log p = g s - dH p (log p + 1),  dz = d log p - p sum(d log p).
#include <ATen/ATen.h>

#include <array>
#include <cmath>
#include <limits>

#include "layout.h"
#include "vmath.h"

namespace projection_layers {

namespace {
// log_softmax of one row block, as torch's: e_j = exp(z_j - max) into e; returns (max, log sum e,
// 1 / sum e, H), so that p_j = e_j / sum e and log p_j = (z_j - max) - log sum e (exact for the
// largest logit). With kEntropy, H = -sum p log p = log sum e - (sum e_j (z_j - max)) / sum e
// (two non-negative terms, the sum's terms all of one sign; compensated, since the output is
// sensitive to H where alpha is close to 1), else H = 0. The forward and softmax_min_entropy call
// this (so the policies' bound test sees the forward's H); the backward takes p = exp(log p) from
// the saved max and log sum e, the forward's p up to rounding.
template <bool kEntropy, typename T, typename Layout>
inline std::array<Vectorized<T>, 4> softmax_row(const Layout& L, const T* z, T* e) {
  using V = Vectorized<T>;
  const T neg_inf = -std::numeric_limits<T>::infinity();
  V mx(neg_inf);
  for (int64_t j = 0; j < L.cols(); ++j) mx = at::vec::maximum(mx, L.keep(j, L.col(z, j), neg_inf));
  mx = L.max(mx);
  V se(T(0));
  CompensatedSum<T> ez[2];  // even and odd columns: two dependency chains of half the length
  for (int64_t j = 0; j < L.cols(); ++j) {
    const V zj = L.col(z, j) - mx;
    const V ej = fast_exp(zj);
    L.set_col(e, j, ej);
    se = se + L.keep(j, ej, T(0));
    if constexpr (kEntropy) ez[j & 1].add(L.keep(j, ej * zj, T(0)));
  }
  se = L.sum(se);
  const V log_se = fast_log(se), inv_se = V(T(1)) / se;
  V h(T(0));
  if constexpr (kEntropy) {
    const V sum_ez = (ez[0].sum - ez[0].carry) + (ez[1].sum - ez[1].carry);
    h = log_se - L.sum(sum_ez) * inv_se;
  }
  return {mx, log_se, inv_se, h};
}
}  // namespace

// beta: one bound per row, or empty to use beta_scalar for every row. Returns (out, stats) with
// stats [4, rows] = (alpha, gap (0 on inactive rows), max z, log sum exp(z - max)): the backward
// recomputes p = exp(z - max - log sum) from the logits (cheaper than a second [rows, n] output).
std::vector<at::Tensor> softmax_projection_forward(const at::Tensor& logits,
                                                   const at::Tensor& beta, double beta_scalar,
                                                   double alpha_cap) {
  const int64_t rows = logits.size(0), n = logits.size(1);
  auto out = at::empty_like(logits);
  auto stats = at::empty({4, rows}, logits.options());
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "softmax_projection_forward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T* Z = logits.data_ptr<T>();
    const bool per_row = beta.numel() > 0;
    const T* B = per_row ? beta.data_ptr<T>() : nullptr;
    const V b_all(static_cast<T>(beta_scalar));
    T* O = out.data_ptr<T>();
    T* AL = stats.data_ptr<T>();
    T *GA = AL + rows, *MX = AL + 2 * rows, *LS = AL + 3 * rows;
    const V log_n(static_cast<T>(std::log(static_cast<double>(n)))), zero(0), one(1);
    const V inv_n(T(1) / T(n)), cap(static_cast<T>(alpha_cap));
    // each step over a group of blocks, so that their per-row chains (reductions, log, divisions)
    // overlap
    for_each_row_group<T>(rows, n, 2, kRowModeMinD<T>, [&](auto* Ls, T* const* scratch, int count) {
      std::array<std::array<V, 4>, kGroup> row;  // max, log sum e, 1 / sum e, H
      for (int k = 0; k < count; ++k) {
        T* z = Ls[k].buf(scratch[k], 0);  // logits
        T* e = Ls[k].buf(scratch[k], 1);  // exp(z - max), then out
        Ls[k].load(Z, z);
        row[k] = softmax_row<true>(Ls[k], z, e);
      }
      for (int k = 0; k < count; ++k) {
        auto& L = Ls[k];
        T* z = L.buf(scratch[k], 0);
        T* e = L.buf(scratch[k], 1);
        const auto [mx, log_se, inv_se, h] = row[k];
        const V b = per_row ? L.row(B) : b_all;
        const V on = h < b;
        const V gap = select(on, log_n - h, one);
        V alpha = at::vec::clamp((log_n - b) / gap, zero, cap);
        alpha = select(on, alpha, one);
        if (on.zero_mask() == (1 << lanes<T>()) - 1) {  // no row of the block active: log p
          for (int64_t j = 0; j < L.cols(); ++j) L.set_col(z, j, (L.col(z, j) - mx) - log_se);
          L.store(z, O);
        } else {
          const V a_inv_se = alpha * inv_se, rest = (one - alpha) * inv_n;
          const bool all_on = on.zero_mask() == 0;  // every active row (a row-mode row always)
          for (int64_t j = 0; j < L.cols(); ++j) {
            const V log_mix = fast_log(at::vec::fmadd(a_inv_se, L.col(e, j), rest));
            L.set_col(e, j, all_on ? log_mix : select(on, log_mix, (L.col(z, j) - mx) - log_se));
          }
          L.store(e, O);
        }
        L.put_row(alpha, AL);
        L.put_row(select(on, gap, zero), GA);  // gap 0 marks an inactive row
        L.put_row(mx, MX);
        L.put_row(log_se, LS);
      }
    });
  });
  return {out, stats};
}

// s = alpha p / pi with pi = alpha p + (1 - alpha) / n (the forward's mixture; 1 where inactive);
// stats: the forward's. p = exp(log p) with log p = (z - max) - log sum, as the forward's up to
// rounding (the forward's p is e / sum e).
at::Tensor softmax_projection_backward(const at::Tensor& grad, const at::Tensor& logits,
                                       const at::Tensor& stats) {
  const int64_t rows = logits.size(0), n = logits.size(1);
  auto g_logits = at::empty_like(logits);
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "softmax_projection_backward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T *G = grad.data_ptr<T>(), *Z = logits.data_ptr<T>(), *AL = stats.data_ptr<T>();
    const T *GA = AL + rows, *MX = AL + 2 * rows, *LS = AL + 3 * rows;
    T* DZ = g_logits.data_ptr<T>();
    const V zero(0), one(1), inv_n(T(1) / T(n));
    for_each_row_group<T>(rows, n, 3, kRowModeMinD<T>, [&](auto* Ls, T* const* scratch, int count) {
      std::array<V, kGroup> d_h;
      for (int k = 0; k < count; ++k) {
        auto& L = Ls[k];
        T *g = L.buf(scratch[k], 0), *z = L.buf(scratch[k], 1), *e = L.buf(scratch[k], 2);
        L.load(G, g);
        L.load(Z, z);
        const V mx = L.row(MX), log_se = L.row(LS);  // not summed: z - max is exact near max
        const V a = L.row(AL), gp = L.row(GA);
        const V on = gp > zero;
        const bool none_on = on.zero_mask() == (1 << lanes<T>()) - 1;
        const V rest = (one - a) * inv_n;
        // sum g (1 - s) directly, 1 - s = rest / pi: not sum g - sum g s, whose cancellation
        // the factor alpha / (1 - alpha) below amplifies where alpha is close to 1
        V sum_gs = zero, sum_gt = zero;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V gj = L.col(g, j);
          const V lp = (L.col(z, j) - mx) - log_se;  // as the forward's
          const V p = fast_exp(lp);
          L.set_col(z, j, lp);  // z now holds log p
          L.set_col(e, j, p);
          V gs = gj;
          if (!none_on) {
            const V ap = a * p;
            const V inv_pi = one / (ap + rest);
            gs = select(on, gj * (ap * inv_pi), gj);
            sum_gt = sum_gt + L.keep(j, select(on, gj * (rest * inv_pi), zero), T(0));
          }
          L.set_col(g, j, gs);  // g now holds g s
          sum_gs = sum_gs + L.keep(j, gs, T(0));
        }
        sum_gs = L.sum(sum_gs);
        sum_gt = L.sum(sum_gt);
        const V keep = select(on, one - a, one);
        const V dh = (sum_gs - a * sum_gt / keep) / select(on, gp, one);
        d_h[k] = select(on, dh, zero);
      }
      for (int k = 0; k < count; ++k) {
        auto& L = Ls[k];
        T *g = L.buf(scratch[k], 0), *z = L.buf(scratch[k], 1), *e = L.buf(scratch[k], 2);
        V sum_d = zero;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V p = L.col(e, j);
          const V dj = L.col(g, j) - d_h[k] * at::vec::fmadd(p, L.col(z, j), p);
          L.set_col(g, j, dj);
          sum_d = sum_d + L.keep(j, dj, T(0));
        }
        sum_d = L.sum(sum_d);
        for (int64_t j = 0; j < L.cols(); ++j) L.set_col(g, j, L.col(g, j) - L.col(e, j) * sum_d);
        L.store(g, DZ);
      }
    });
  });
  return g_logits;
}

}  // namespace projection_layers

namespace projection_layers {

// min over rows of H(softmax(z)) (no gradient): the policies' test of whether the bound binds
double softmax_min_entropy(const at::Tensor& logits) {
  const int64_t rows = logits.size(0), n = logits.size(1);
  if (rows == 0) return std::numeric_limits<double>::infinity();
  double result = 0;
  // called once per environment step in rollouts: no tensor is allocated (a plain buffer, and a
  // double back) so that the call is one C++ function and no dispatcher round trip
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "softmax_min_entropy", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T* Z = logits.data_ptr<T>();
    std::vector<T> entropy(static_cast<size_t>(rows));
    T* H = entropy.data();
    for_each_row_block<T>(rows, n, 2, [&](auto& L, T* scratch) {
      T *z = L.buf(scratch, 0), *e = L.buf(scratch, 1);
      L.load(Z, z);
      L.put_row(softmax_row<true>(L, z, e)[3], H);
    });
    T lowest = H[0];  // NaN-propagating, as torch's min
    for (int64_t r = 1; r < rows; ++r) lowest = (H[r] < lowest || H[r] != H[r]) ? H[r] : lowest;
    result = static_cast<double>(lowest);
  });
  return result;
}

at::Tensor softmax_projected_logits(const at::Tensor& logits, double beta, double alpha_cap) {
  if (softmax_min_entropy(logits) >= beta) return logits;
  return softmax_projection_forward(logits, at::empty({0}, logits.options()), beta, alpha_cap)[0];
}

}  // namespace projection_layers
