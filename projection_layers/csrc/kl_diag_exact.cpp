// The root of the exact diagonal KL projection (exact=True), fused: the no-grad part of
// projection_layers/exact.py's dampen_exact_diag, i.e. _cov_root (with _eigen, _cov_terms and
// _bracketed_newton) followed by _cov_correction, on rows that all need the root (the caller
// passes only the rows where the closed form lands inside). This file follows them step by step,
// with the same clamps, floors, 0/1-mask arithmetic and NaN handling; only the order of the sums
// over j differs (rounding).
//
// Per row, with log_lam_j = log lambda_j, c1 = c(1) = r + e (given: where t is close to c1 the
// root depends on the rounding of c1 - t, so the caller passes the value the eager path uses),
// t = target, eta_lo = the closed-form eta2, tiny / top = the smallest normal /
// largest finite number, big = -(log(tiny) + 1):
//   bracket: eta_lo' = clamp(eta_lo, tiny, 1), u_p = log eta_lo' - log max(1 - eta_lo', tiny),
//     Q = sum_j expm1(|log_lam_j|)^2, l2 = min((log max(4t, tiny) - log Q) / 2, -log 2),
//     u_2 = l2 - log1p(-exp l2), lo = clamp(max(u_p, u_2), -big, big), hi = big;
//   F(u) = log c - log rest - log(max(t, tiny) / max(c1 - t, tiny)) with (c, rest) = the
//     _cov_terms pair at log eta = logsigmoid(u), log gamma = log eta - u, floored at tiny, and
//     F' = slope (1/c + 1/rest);
//   `steps` safeguarded Newton steps from u = lo (_bracketed_newton);
//   out: log_eta = logsigmoid(u), log_gamma = logsigmoid(-u), and the correction terms
//     dlog_j = (a_j - eta) / (eta s_j), a_j = exp(log_eta + log_lam_j), s_j = a_j + gamma,
//     dc = 0.5 sum_j (a_j - eta) dlog_j, replaced by 1 where not > 0.
#include <ATen/ATen.h>

#include <cmath>
#include <limits>

#include "layout.h"

namespace projection_layers {

namespace {

// log sigmoid(x) = min(x, 0) - log1p(exp(-|x|)), as torch's CPU kernel
template <typename T>
inline Vectorized<T> log_sigmoid(const Vectorized<T>& x) {
  const Vectorized<T> zero(T(0));
  return at::vec::minimum(x, zero) - (zero - x.abs()).exp().log1p();
}

// 1 where the comparison mask is set, else 0
template <typename T>
inline Vectorized<T> ones_where(const Vectorized<T>& mask) {
  return select(mask, Vectorized<T>(T(1)), Vectorized<T>(T(0)));
}

void check_rows(const at::Tensor& t, int64_t rows, const at::Tensor& like, const char* what) {
  TORCH_CHECK(t.dim() == 1 && t.size(0) == rows, what, " must have one entry per row");
  TORCH_CHECK(t.is_contiguous() && t.scalar_type() == like.scalar_type() && t.device().is_cpu(),
              what, " must be a contiguous CPU tensor of log_lam's dtype");
}

}  // namespace

// log_lam [k, d]; c1, target, eta_lo [k]. Returns (log_eta [k], log_gamma [k], dlog [k, d],
// dc [k]) and, if `correct`, the terms of dampen_exact_diag's differentiable correction at the
// root: z [k, d] with exact_log_std = q_log_std + z (z = (log s + delta dlog) / 2), a [k, d],
// s [k, d] and k_delta [k] = d delta / d (t - c*) (1/dc where the correction is kept, else 0).
std::vector<at::Tensor> kl_diag_exact_root(const at::Tensor& log_lam, const at::Tensor& c1,
                                           const at::Tensor& target, const at::Tensor& eta_lo,
                                           int64_t steps, bool correct) {
  TORCH_CHECK(log_lam.dim() == 2 && log_lam.is_contiguous() && log_lam.device().is_cpu(),
              "log_lam must be a contiguous CPU tensor [rows, d]");
  TORCH_CHECK(log_lam.size(1) >= 1, "log_lam must have d >= 1");
  const int64_t rows = log_lam.size(0), d = log_lam.size(1);
  check_rows(c1, rows, log_lam, "c1");
  check_rows(target, rows, log_lam, "target");
  check_rows(eta_lo, rows, log_lam, "eta_lo");
  auto log_eta = at::empty({rows}, log_lam.options());
  auto log_gamma = at::empty({rows}, log_lam.options());
  auto dlog = at::empty_like(log_lam);
  auto dc = at::empty({rows}, log_lam.options());
  at::Tensor z, a_out, s_out, k_delta;
  if (correct) {
    z = at::empty_like(log_lam);
    a_out = at::empty_like(log_lam);
    s_out = at::empty_like(log_lam);
    k_delta = at::empty({rows}, log_lam.options());
  }
  AT_DISPATCH_FLOATING_TYPES(log_lam.scalar_type(), "kl_diag_exact_root", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T *LL = log_lam.data_ptr<T>(), *TG = target.data_ptr<T>(), *EL = eta_lo.data_ptr<T>();
    const T* C1 = c1.data_ptr<T>();
    T *LE = log_eta.data_ptr<T>(), *LG = log_gamma.data_ptr<T>(), *DL = dlog.data_ptr<T>();
    T* DC = dc.data_ptr<T>();
    T *Z = correct ? z.data_ptr<T>() : nullptr, *A = correct ? a_out.data_ptr<T>() : nullptr;
    T *S = correct ? s_out.data_ptr<T>() : nullptr, *KC = correct ? k_delta.data_ptr<T>() : nullptr;
    const T tiny_s = std::numeric_limits<T>::min(), top_s = std::numeric_limits<T>::max();
    const T big_s = -(std::log(tiny_s) + T(1));
    const V zero(0), one(1), half(0.5), four(4), tiny(tiny_s), top(top_s), big(big_s);
    const V neg_log2(-std::log(T(2)));
    for_each_row_block<T>(rows, d, 4, [&](auto& L, T* scratch) {
      T *ll = L.buf(scratch, 0), *lam = L.buf(scratch, 1), *w = L.buf(scratch, 2);
      T* w_inv = L.buf(scratch, 3);
      L.load(LL, ll);  // tail lanes 0: lambda = 1, w = w_inv = 0 (and masked anyway)
      const V t = L.row(TG);
      // _eigen and Q
      V sum_q = zero;
      for (int64_t j = 0; j < L.cols(); ++j) {
        const V lj = L.col(ll, j);
        const V aj = lj.abs().expm1();
        L.set_col(lam, j, at::vec::clamp_max(lj.exp(), top));
        L.set_col(w, j, at::vec::clamp_max(lj.expm1(), top));
        L.set_col(w_inv, j, at::vec::clamp_max((zero - lj).expm1(), top));
        sum_q = sum_q + L.keep(j, aj * aj, T(0));
      }
      const V q = L.sum(sum_q);
      const V c1_raw = L.row(C1);
      // nan_to_num(c1, nan=top, posinf=top) (-inf: the lowest finite number)
      const V c1n = select(c1_raw != c1_raw, top,
                           select(c1_raw == V(std::numeric_limits<T>::infinity()), top,
                                  select(c1_raw == V(-std::numeric_limits<T>::infinity()),
                                         zero - top, c1_raw)));
      // the bracket
      const V el = at::vec::clamp(L.row(EL), tiny, one);
      const V u_p = el.log() - at::vec::clamp_min(one - el, tiny).log();
      const V log_eta2 =
          at::vec::clamp_max(half * (at::vec::clamp_min(four * t, tiny).log() - q.log()), neg_log2);
      const V u_2 = log_eta2 - (zero - log_eta2.exp()).log1p();
      V lo = at::vec::clamp(at::vec::maximum(u_p, u_2), zero - big, big);
      V hi = big;
      const V log_ratio =
          at::vec::clamp_min(t, tiny).log() - at::vec::clamp_min(c1_raw - t, tiny).log();
      // _bracketed_newton on F
      V u = lo;
      for (int64_t step = 0; step < steps; ++step) {
        const V le = log_sigmoid(u);
        const V eta = le.exp(), gamma = (le - u).exp();
        const V low = ones_where(le <= neg_log2), high = one - low, sign = high - low;
        V sum_slope = zero, sum_small = zero;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V x = eta * L.col(w, j);
          const V s = gamma + eta * L.col(lam, j);
          const V arg = low * x + high * (gamma * L.col(w_inv, j));
          const V lin = low * x + high * (gamma * L.col(w, j));
          sum_slope = sum_slope + L.keep(j, (x * x) / s, T(0));
          sum_small = sum_small + L.keep(j, lin + sign * arg.log1p(), T(0));
        }
        const V slope = half * gamma * L.sum(sum_slope);
        const V small = half * L.sum(sum_small);
        const V other = c1n - small;
        const V c = at::vec::clamp_min(low * small + high * other, tiny);
        const V rest = at::vec::clamp_min(low * other + high * small, tiny);
        const V val = c.log() - rest.log() - log_ratio;
        const V fprime = slope * (one / c + one / rest);
        const V left = ones_where(val <= zero), right = one - left;  // NaN: right
        lo = lo * right + left * u;
        hi = hi * left + right * u;
        V newton = u - val / fprime;
        const V ok = ones_where((newton >= lo) & (newton <= hi));
        newton = select((newton - newton) == zero, newton, zero);  // nan_to_num(.., 0, 0, 0)
        u = (half * (lo + hi)) * (one - ok) + ok * newton;
      }
      const V le = log_sigmoid(u), lg = log_sigmoid(zero - u);
      // _cov_correction (and, for the correction, c(eta*) = 0.5 sum_j (a_j - eta - log s_j))
      const V eta = le.exp(), gamma = lg.exp();
      V sum_dc = zero, sum_c = zero;
      for (int64_t j = 0; j < L.cols(); ++j) {
        const V a = (le + L.col(ll, j)).exp();
        const V s = a + gamma;
        const V dl = (a - eta) / (eta * s);
        L.set_col(lam, j, dl);
        sum_dc = sum_dc + L.keep(j, (a - eta) * dl, T(0));
        if (correct) {
          const V log_s = s.log();
          L.set_col(w, j, a);
          L.set_col(w_inv, j, s);
          L.set_col(ll, j, log_s);  // ll now holds log s
          sum_c = sum_c + L.keep(j, a - eta - log_s, T(0));
        }
      }
      const V dcv = half * L.sum(sum_dc);
      const V dc_row = select(dcv > zero, dcv, one);
      L.store(lam, DL);
      L.put_row(le, LE);
      L.put_row(lg, LG);
      L.put_row(dc_row, DC);
      if (correct) {
        // _safe_delta: delta = -(c* - t) / dc where |delta| <= 1e-3 eta gamma, else 0
        const V raw = (zero - (half * L.sum(sum_c) - t)) / dc_row;
        const V ok = raw.abs() <= V(T(1e-3)) * (le + lg).exp();
        const V delta = select(ok, raw, zero);
        for (int64_t j = 0; j < L.cols(); ++j)
          L.set_col(ll, j, half * (L.col(ll, j) + delta * L.col(lam, j)));
        L.store(ll, Z);
        L.store(w, A);
        L.store(w_inv, S);
        L.put_row(select(ok, one / dc_row, zero), KC);
      }
    });
  });
  if (correct) return {log_eta, log_gamma, dlog, dc, z, a_out, s_out, k_delta};
  return {log_eta, log_gamma, dlog, dc};
}

}  // namespace projection_layers
