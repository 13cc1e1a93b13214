// Exact-boundary soft-max entropy projection (exact=True), fused. The math, the solver and its
// constants are those of projection_layers/exact.py (_softmax_root, _bracketed_newton,
// _mixture, _BoundaryMixture); this file follows them step by step.
//
// forward, per row: log r = log_softmax(z), r, H = -sum r log r, active = H < beta. Where
// active, v = log alpha solves F(v) = log(log n - H(p(v))) - log(log n - beta) = 0,
// p(v) = max(alpha r + (1 - alpha)/n, tiny), by `steps` safeguarded Newton steps from
// lo = clamp(max(log(gap / (log n - H)), (log(gap) - log chi2(r||u)) / 2), floor, 0), hi = 0
// (gap = log n - beta floored at tiny inside the logs, floor = log(tiny) + 1 + log n): each step
// shrinks the bracket with the sign of F (NaN counts as positive) and takes the Newton step, or
// the midpoint if that step is not finite or leaves the bracket. out = log p(v) where active,
// else log r (and v = 0).
// The forward also returns, per row, s = dF/dv with F = H(p) - beta,
//   s = -alpha sum_i (out_i + 1)(r_i - 1/n),
// replaced by -1 where it is not < -tiny, and 0 on inactive rows (the backward's row marker).
//
// backward (implicit function theorem; g = dL/d out, g_v = dL/dv, zero when not given):
//   c = [alpha sum_i g_i (r_i - 1/n) / p_i + g_v] / s   (0 where inactive; also dL/d beta),
//   d log r_i = alpha r_i (g_i / p_i + c (out_i + 1)) where active, else g_i,
//   dz = d log r - r sum(d log r).
//
// Layouts (layout.h): the backward runs in for_each_row_block as the other kernels. The forward
// runs the same TileLayout / RowLayout bodies through for_each_row_group (layout.h), which
// hands the body up to kGroup blocks at once so that the per-block Newton chains overlap, and
// keeps tiles up to longer rows (kExactRowModeMinD) since that chain costs a row-mode row ~15
// vector transcendentals of broadcast per-row values.
#include <ATen/ATen.h>

#include <array>
#include <cmath>

#include "layout.h"

namespace projection_layers {

namespace {

// true if any lane of a comparison mask is set
template <typename T>
inline bool any_lane(const Vectorized<T>& mask) {
  constexpr int W = lanes<T>();
  using I = at::vec::int_same_size_t<T>;
  alignas(64) T m[W];
  mask.store(m);
  for (int k = 0; k < W; ++k) {
    I bits;
    std::memcpy(&bits, &m[k], sizeof(T));
    if (bits != 0) return true;
  }
  return false;
}

// log inside the Newton steps: Sleef's 3.5-ulp log where the vector ISA has one, ~1.5x faster
// than V::log (1 ulp), which the output uses. The step count is fixed, so F is evaluated to
// about the accuracy of its sums either way (measured: |H - beta| <= 4e-15 in float64).
template <typename T>
inline Vectorized<T> newton_log(const Vectorized<T>& x) {
#if defined(CPU_CAPABILITY_AVX512)
  if constexpr (std::is_same_v<T, float>) return Sleef_logf16_u35(x);
  else return Sleef_logd8_u35(x);
#elif defined(CPU_CAPABILITY_AVX2)
  if constexpr (std::is_same_v<T, float>) return Sleef_logf8_u35(x);
  else return Sleef_logd4_u35(x);
#else
  return x.log();
#endif
}

void check_rows(const at::Tensor& t, int64_t rows, const at::Tensor& like, const char* what) {
  if (t.numel() == 0) return;
  TORCH_CHECK(t.dim() == 1 && t.size(0) == rows, what, " must have one entry per row");
  TORCH_CHECK(t.is_contiguous() && t.scalar_type() == like.scalar_type(), what,
              " must be contiguous, of the logits' dtype");
}

void check_matrix(const at::Tensor& t, const at::Tensor& like, const char* what) {
  TORCH_CHECK(t.dim() == 2 && t.sizes() == like.sizes(), what, " must be [rows, n]");
  TORCH_CHECK(t.is_contiguous() && t.scalar_type() == like.scalar_type() && t.device().is_cpu(),
              what, " must be a contiguous CPU tensor of the logits' dtype");
}

// tiles for rows shorter than this (the forward's per-block chain pays for the transposes up to
// longer rows than the closed-form kernel's kRowModeMinD; measured: the crossover is where a
// tile's buffer outgrows ~16 KiB, d = 256 with 512-bit vectors)
template <typename T>
constexpr int64_t kExactRowModeMinD =
    std::max<int64_t>(kRowModeMinD<T>, 16384 / (lanes<T>() * static_cast<int64_t>(sizeof(T))));

}  // namespace

// logits [rows, n]; beta: one bound per row, or empty to use beta_scalar for every row;
// steps: Newton steps (NEWTON_STEPS["softmax"]). Returns {out [rows, n], log_r [rows, n],
// v [rows], slope [rows]}: out = log p, log_r = log_softmax(logits), v = log alpha (0 where
// inactive), slope = dF/dv < 0 where active, 0 where inactive.
std::vector<at::Tensor> softmax_exact_forward(const at::Tensor& logits, const at::Tensor& beta,
                                              double beta_scalar, int64_t steps) {
  TORCH_CHECK(logits.dim() == 2 && logits.device().is_cpu() && logits.is_contiguous(),
              "logits must be a contiguous [rows, n] CPU tensor");
  const int64_t rows = logits.size(0), n = logits.size(1);
  check_rows(beta, rows, logits, "beta");
  auto out = at::empty_like(logits);
  auto log_r_out = at::empty_like(logits);
  auto v_out = at::empty({rows}, logits.options());
  auto slope_out = at::empty({rows}, logits.options());
  if (rows == 0 || n == 0) return {out, log_r_out, v_out, slope_out};
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "softmax_exact_forward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T* Z = logits.data_ptr<T>();
    const bool per_row = beta.numel() > 0;
    const T* B = per_row ? beta.data_ptr<T>() : nullptr;
    const V b_all(static_cast<T>(beta_scalar));
    T *O = out.data_ptr<T>(), *LR = log_r_out.data_ptr<T>();
    T *VO = v_out.data_ptr<T>(), *SO = slope_out.data_ptr<T>();
    const double log_n_d = std::log(static_cast<double>(n));
    const T tiny_s = std::numeric_limits<T>::min();
    const V log_n(static_cast<T>(log_n_d)), zero(0), one(1), half(T(0.5)), n_v(static_cast<T>(n));
    const V inv_n(static_cast<T>(1.0 / static_cast<double>(n))), neg_inv_n(zero - inv_n);
    const V tiny(tiny_s), neg_tiny(-tiny_s);
    // _log_floor(dtype) + log n, as exact.py computes it (in double)
    const V v_floor(static_cast<T>(std::log(static_cast<double>(tiny_s)) + 1.0 + log_n_d));
    const T neg_inf = -std::numeric_limits<T>::infinity();
    struct Solve {  // per-row values of one block of the group
      V on, lo, hi, v, log_target;
      bool live;  // some row of the block is active
    };
    const int64_t row_mode = kExactRowModeMinD<T>;
    for_each_row_group<T>(rows, n, 2, row_mode, [&](auto* Ls, T* const* scratch, int count) {
      std::array<Solve, kGroup> st;
      for (int k = 0; k < count; ++k) {  // log_softmax, entropy and the bracket
        auto& L = Ls[k];
        T* z = L.buf(scratch[k], 0);  // logits, then log r
        T* e = L.buf(scratch[k], 1);  // exp(z - max), then r, then out
        L.load(Z, z);
        V mx(neg_inf);
        for (int64_t j = 0; j < L.cols(); ++j)
          mx = at::vec::maximum(mx, L.keep(j, L.col(z, j), neg_inf));
        mx = L.max(mx);
        V se = zero;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V ej = (L.col(z, j) - mx).exp();
          L.set_col(e, j, ej);
          se = se + L.keep(j, ej, T(0));
        }
        se = L.sum(se);
        const V log_se = se.log(), inv_se = one / se;
        CompensatedSum<T> neg_h;
        V chi2 = zero;  // n sum (r - 1/n)^2 = mean (n r - 1)^2 (exact.py: expm1(log r + log n))
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V lr = (L.col(z, j) - mx) - log_se;  // as log_softmax: exact for the largest logit
          const V r = L.col(e, j) * inv_se;
          L.set_col(z, j, lr);
          L.set_col(e, j, r);
          neg_h.add(L.keep(j, r * lr, T(0)));
          const V t = at::vec::fmsub(n_v, r, one);
          chi2 = chi2 + L.keep(j, t * t, T(0));
        }
        const V h = zero - L.sum(neg_h.sum - neg_h.carry), b = per_row ? L.row(B) : b_all;
        Solve& s = st[k];
        s.on = h < b;
        s.live = any_lane(s.on);
        L.store(z, LR);
        if (!s.live) {  // every row of the block feasible: out = log r, v = 0
          L.store(z, O);
          L.put_row(zero, VO);
          L.put_row(zero, SO);
          continue;
        }
        // _softmax_root's bracket
        const V gap = log_n - b;
        s.log_target = at::vec::maximum(gap, tiny).log();
        const V divergence = select(s.on, log_n - h, one);
        chi2 = at::vec::maximum(L.sum(chi2) / n_v, tiny);
        const V lo = at::vec::maximum(at::vec::maximum(gap / divergence, tiny).log(),
                                      half * (s.log_target - chi2.log()));
        s.lo = s.v = at::vec::clamp(lo, v_floor, zero);
        s.hi = zero;
      }
      // _bracketed_newton on F(v) = log(log n - H(p(v))) - log_target, all blocks per step
      for (int64_t step = 0; step < steps; ++step) {
        for (int k = 0; k < count; ++k) {
          Solve& s = st[k];
          if (!s.live) continue;
          auto& L = Ls[k];
          const T* e = L.buf(scratch[k], 1);
          const V alpha = s.v.exp(), rest = s.v.expm1() * neg_inv_n;
          CompensatedSum<T> s1;  // sum p log p; log n + s1 cancels near the uniform distribution
          V s2 = zero;           // sum (r - 1/n) log p
          for (int64_t j = 0; j < L.cols(); ++j) {
            const V r = L.col(e, j);
            const V p = at::vec::maximum(at::vec::fmadd(alpha, r, rest), tiny);
            const V lp = newton_log(p);
            s1.add(L.keep(j, p * lp, T(0)));
            s2 = s2 + L.keep(j, (r - inv_n) * lp, T(0));
          }
          const V g = at::vec::maximum(log_n + L.sum(s1.sum - s1.carry), tiny);  // log n - H(p)
          const V val = newton_log(g) - s.log_target;
          const V left = val <= zero;  // false for NaN
          s.lo = select(left, s.v, s.lo);
          s.hi = select(left, s.hi, s.v);
          // the slope is dF/dv = alpha sum (r - 1/n) log p / g
          const V newton = s.v - val * g / (alpha * L.sum(s2));
          const V ok = (newton >= s.lo) & (newton <= s.hi);  // false for NaN
          s.v = select(ok, newton, half * (s.lo + s.hi));
        }
      }
      for (int k = 0; k < count; ++k) {  // the mixture, and dF/dv at the root for the backward
        const Solve& s = st[k];
        if (!s.live) continue;
        auto& L = Ls[k];
        const T* z = L.buf(scratch[k], 0);
        T* e = L.buf(scratch[k], 1);
        const V v = select(s.on, s.v, zero);
        const V alpha = v.exp(), rest = v.expm1() * neg_inv_n;
        V df = zero;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V r = L.col(e, j);
          const V o = at::vec::maximum(at::vec::fmadd(alpha, r, rest), tiny).log();
          df = df + L.keep(j, (o + one) * (r - inv_n), T(0));
          L.set_col(e, j, select(s.on, o, L.col(z, j)));
        }
        df = zero - alpha * L.sum(df);
        df = select(df < neg_tiny, df, zero - one);
        L.store(e, O);
        L.put_row(v, VO);
        L.put_row(select(s.on, df, zero), SO);
      }
    });
  });
  return {out, log_r_out, v_out, slope_out};
}

// grad: dL/d out [rows, n]; grad_v: dL/dv [rows], or empty for zero; out, log_r, v, slope: as
// returned by softmax_exact_forward. Returns {dL/d logits [rows, n], dL/d beta [rows]}.
std::vector<at::Tensor> softmax_exact_backward(const at::Tensor& grad, const at::Tensor& grad_v,
                                               const at::Tensor& out, const at::Tensor& log_r,
                                               const at::Tensor& v, const at::Tensor& slope) {
  TORCH_CHECK(out.dim() == 2, "out must be [rows, n]");
  const int64_t rows = out.size(0), n = out.size(1);
  check_matrix(grad, out, "grad");
  check_matrix(log_r, out, "log_r");
  check_matrix(out, out, "out");
  check_rows(grad_v, rows, out, "grad_v");
  TORCH_CHECK(v.numel() == rows && slope.numel() == rows,
              "v and slope must have one entry per row");
  check_rows(v, rows, out, "v");
  check_rows(slope, rows, out, "slope");
  auto g_logits = at::empty_like(out);
  auto g_beta = at::empty({rows}, out.options());
  if (rows == 0 || n == 0) {
    g_beta.zero_();
    return {g_logits, g_beta};
  }
  AT_DISPATCH_FLOATING_TYPES(out.scalar_type(), "softmax_exact_backward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T *G = grad.data_ptr<T>(), *O = out.data_ptr<T>(), *LR = log_r.data_ptr<T>();
    const T *VV = v.data_ptr<T>(), *SL = slope.data_ptr<T>();
    const bool has_gv = grad_v.numel() > 0;
    const T* GV = has_gv ? grad_v.data_ptr<T>() : nullptr;
    T *DZ = g_logits.data_ptr<T>(), *GB = g_beta.data_ptr<T>();
    const V zero(0), one(1), inv_n(static_cast<T>(1.0 / static_cast<double>(n)));
    for_each_row_block<T>(rows, n, 3, [&](auto& L, T* scratch) {
      T *g = L.buf(scratch, 0), *o = L.buf(scratch, 1), *lr = L.buf(scratch, 2);
      L.load(G, g);
      L.load(LR, lr);
      const V sl = L.row(SL);
      const V on = sl < zero;  // active rows have slope < 0, the others 0
      V sum = zero;
      if (!any_lane(on)) {  // the log_softmax backward alone
        for (int64_t j = 0; j < L.cols(); ++j) {
          L.set_col(lr, j, L.col(lr, j).exp());  // lr now holds r
          sum = sum + L.keep(j, L.col(g, j), T(0));
        }
        L.put_row(zero, GB);
      } else {
        L.load(O, o);
        const V alpha = select(on, L.row(VV), zero).exp();
        V s = zero;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V r = L.col(lr, j).exp();
          const V gj = L.col(g, j);
          const V gp = select(on, gj * (zero - L.col(o, j)).exp(), gj);  // g / p where active
          L.set_col(lr, j, r);  // lr now holds r
          L.set_col(g, j, gp);
          s = s + L.keep(j, gp * (r - inv_n), T(0));
        }
        s = alpha * L.sum(s);
        if (has_gv) s = s + L.row(GV);
        const V c = select(on, s / select(on, sl, zero - one), zero);
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V gp = L.col(g, j);
          const V d =
              select(on, alpha * L.col(lr, j) * at::vec::fmadd(c, L.col(o, j) + one, gp), gp);
          L.set_col(g, j, d);  // g now holds d log r
          sum = sum + L.keep(j, d, T(0));
        }
        L.put_row(c, GB);
      }
      sum = L.sum(sum);
      for (int64_t j = 0; j < L.cols(); ++j) L.set_col(g, j, L.col(g, j) - L.col(lr, j) * sum);
      L.store(g, DZ);
    });
  });
  return {g_logits, g_beta};
}

}  // namespace projection_layers
