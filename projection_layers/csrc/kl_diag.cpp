// The diagonal KL projections of Sec. 3, fused: entropy_kl_projection (Prop. 2 entropy shift, then
// the Sec. 3 rule eta2 = (eps - max(e, 0)) / (m + r)) and kl_projection (no shift, eta2 = eps/KL).
// The steps F1-F6 (forward) and B1-B4 (backward, gradients for the mean and lam only) are those of
// kl_diag_math.md, followed literally from the PyTorch model kl_diag_model.py, which is tested
// against the reference projection_layers/kl.py.
#include <ATen/ATen.h>

#include <array>
#include <atomic>
#include <cmath>
#include <limits>
#include <tuple>
#include <type_traits>

#include "layout.h"
#include "vmath.h"

namespace projection_layers {

namespace {
// per-row scalars: active, s, eta, r, c_den, c_num, c_mu, eta1 (the backward's), and move (1 where
// the mean step ran: the exact variant refines the other active rows)
constexpr int kSaved = 9;

// |rho| below which exp(2 rho) is a normal number with room to spare (log of the largest /
// smallest normal is about +-87.3 for float, +-708 for double)
template <typename T>
constexpr T kSafeHalfExp = sizeof(T) == 4 ? T(40) : T(350);

// The forward takes row mode from this row length on: 256 for float32 with AVX-512 (natural
// tiles), not the 4W of the other kernels. Its per-row steps (F4's division, F6's division and
// square root, the record's three divisions) fill all W lanes in a tile but one in row mode, and
// sum_cols folds long rows cheaply. Measured at 10,000 rows, forward in tiles vs row mode (us):
// d = 64 1660 vs 2564, d = 128 4095 vs 6046, d = 200 7636 vs 11010 (and beyond: d = 400 15434 vs
// 21109, d = 1500 58068 vs 85305). The bound is for accuracy: a partial last tile takes the
// transposed path, whose row sums add the d columns one after another (an error bound of d ulp,
// against about d/W in row mode); 256 keeps that within 4x of the 4W the other kernels allow.
// float64 (W = 8) tiles were 2-7% slower at d = 32 to 256. The backward keeps 4W: in tiles it was
// 10% slower at d = 64 and 100 (float32).
template <typename T>
constexpr int64_t kForwardRowModeMinD =
#if defined(CPU_CAPABILITY_AVX512)
    sizeof(T) == 4 ? 256 : kRowModeMinD<T>;
#else
    kRowModeMinD<T>;
#endif
}  // namespace

// mean, lam, q_mean, q_std: [rows, d]; eps_rows/beta_rows: [rows] or empty (then the scalars).
// log q_std is taken here (a separate torch.log pass cost more in reading and writing memory than
// the kernel's log), and so is the check of q_std (> 0 and finite, which the callers must
// raise on: the first element of the result): the kernel reads q_std anyway.
// Returns (q_std_ok, [new_mean, new_std, E = exp(2 rho) [rows, d] (F3's, for the backward),
// saved [9, rows]]).
std::tuple<bool, std::vector<at::Tensor>> kl_diag_forward(
    const at::Tensor& mean, const at::Tensor& lam, const at::Tensor& q_mean,
    const at::Tensor& q_std, const at::Tensor& eps_rows, double eps_scalar,
    const at::Tensor& beta_rows, double beta_scalar, bool entropy) {
  const int64_t rows = mean.size(0), d = mean.size(1);
  auto new_mean = at::empty_like(mean);
  auto new_std = at::empty_like(mean);
  auto big_e = at::empty_like(mean);
  auto saved = at::empty({kSaved, rows}, mean.options());
  std::atomic<bool> q_ok{true};
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "kl_diag_forward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T *MU = mean.data_ptr<T>(), *LAM = lam.data_ptr<T>();
    const T *QM = q_mean.data_ptr<T>(), *QS = q_std.data_ptr<T>();
    const bool eps_per_row = eps_rows.numel() > 0, beta_per_row = beta_rows.numel() > 0;
    const T* EPS = eps_per_row ? eps_rows.data_ptr<T>() : nullptr;
    const T* BETA = beta_per_row ? beta_rows.data_ptr<T>() : nullptr;
    T *NM = new_mean.data_ptr<T>(), *NS = new_std.data_ptr<T>(), *SV = saved.data_ptr<T>();
    T* EX = big_e.data_ptr<T>();
    const V zero(0), one(1), half(0.5), two(2), inv_d(T(1) / T(d));
    const V tiny(std::numeric_limits<T>::min()), eps_all(static_cast<T>(eps_scalar));
    const V beta_all(static_cast<T>(beta_scalar)), inf(std::numeric_limits<T>::infinity());
    // q_std > 0 and finite in every lane of qs (NaN fails both)
    const auto q_valid = [&](const V& qs) {
      return ((qs > zero) & (qs < inf)).zero_mask() == 0;
    };
    // F2: (s, e) from A
    const auto f2 = [&](const V& A, const V& beta) {
      if (!entropy) return std::array<V, 2>{zero, zero - A};
      const V h = A + beta;
      return std::array<V, 2>{at::vec::maximum(zero - h, zero) * inv_d,
                              beta - at::vec::maximum(h, zero)};
    };
    // F4 from (m, r, e)
    struct Eta {
      V on, e_pos, num, den_s, eta_ok, eta;
    };
    const auto f4 = [&](const V& m, const V& r, const V& e, const V& eps) {
      const V kl = m + r + e;
      const V on = kl > eps;
      const V e_pos = entropy ? (e >= zero) : zero;
      const V num = entropy ? eps - select(e_pos, e, zero) : eps;
      const V den = entropy ? m + r : kl;
      const V den_s = select(on, den, one);
      const V eta_raw = select(on, num / den_s, zero);
      const V eta_ok = on & (eta_raw > zero) & (eta_raw <= one);
      const V eta = select(on, at::vec::clamp(eta_raw, zero, one), half);
      return Eta{on, e_pos, num, den_s, eta_ok, eta};
    };
    // F6 (the row part: move and eta1), then the record of the row for the backward
    const auto f6 = [&](const Eta& k, const V& m, const V& r, const V& e2, const V& eps) {
      const V t1 = eps - (k.eta * r + e2);
      const V move = k.on & (m > t1);
      const V ratio_raw = t1 / select(move, m, one);
      const V ratio_ok = move & (ratio_raw >= tiny) & (ratio_raw <= one);
      const V eta1 = select(move, at::vec::clamp(ratio_raw, tiny, one).sqrt(), one);
      return std::array<V, 3>{move, ratio_ok, eta1};
    };
    const auto record = [&](auto& L, const Eta& k, const V& s, const V& m, const V& r,
                            const V& move, const V& ratio_ok, const V& eta1) {
      const V c_den = select(k.eta_ok, one / k.den_s, zero);
      const V c_num = select(k.eta_ok & k.e_pos, one / select(k.eta_ok, k.num, one), zero);
      const V c_mu = select(ratio_ok, one / (two * eta1 * select(ratio_ok, m, one)), zero);
      const V saved_rows[kSaved] = {select(k.on, one, zero), s, select(k.on, k.eta, zero), r,
                                    c_den, c_num, c_mu, eta1, select(move, one, zero)};
      for (int i = 0; i < kSaved; ++i) L.put_row(saved_rows[i], SV + i * rows);
    };
    // F5's choice of path for a block: none active, the direct sum (exp(2 rho) a normal number
    // in every lane), or log space
    const auto f5_path = [&](const V& on, const V& hi, const V& lo) {
      const int lanes_off = on.zero_mask();
      const bool none_on = lanes_off == (1 << lanes<T>()) - 1;
      const bool direct =
          ((hi < V(kSafeHalfExp<T>)) & (lo > V(-kSafeHalfExp<T>))).zero_mask() == 0;
      return std::array<bool, 3>{none_on, lanes_off != 0, direct};
    };
    constexpr int64_t W = lanes<T>();
    // The tile layout's natural path (AVX-512, full tiles): elementwise steps on the tensor's
    // own layout (no transposes), per-row values spread to it, row sums from scratch
    // (TileLayout::sum_cols). Its steps run over a group of tiles at once (nat_steps),
    // so that one tile's chain of gathers, divisions and square roots overlaps the next's.
    struct Nat {
      V eps, beta, m, s, e, hi, lo, r, e2, move, ratio_ok, eta1;
      Eta k4;
      std::array<bool, 3> path;  // none_on, any_off, direct
    };
    const auto nat_steps = [&](TileLayout<T>* Ls, T** sc, int n) {
      std::array<Nat, kGroup> st;
      const auto nat = [](const TileLayout<T>& L, const T* X, int64_t k) {
        return V::loadu(L.natural_ptr(X, k));
      };
      bool ok = true;
      for (int g = 0; g < n; ++g) {  // F1
        const auto& L = Ls[g];
        T *t_a = L.buf(sc[g], 0), *t_w = L.buf(sc[g], 1);
        for (int64_t k = 0; k < d; ++k) {
          const V qs = nat(L, QS, k);
          ok = ok && q_valid(qs);
          const V w = (nat(L, MU, k) - nat(L, QM, k)) / qs;
          (nat(L, LAM, k) - fast_log(qs)).store(t_a + k * W);
          (w * w).store(t_w + k * W);
        }
      }
      if (!ok) q_ok.store(false, std::memory_order_relaxed);
      for (int g = 0; g < n; ++g) {  // F2, F3
        const auto& L = Ls[g];
        Nat& t = st[g];
        T *t_a = L.buf(sc[g], 0), *t_x = L.buf(sc[g], 2);
        t.eps = eps_per_row ? L.row(EPS) : eps_all;
        t.beta = beta_per_row ? L.row(BETA) : beta_all;
        t.m = half * L.sum_cols(L.buf(sc[g], 1));
        const auto [s_, e_] = f2(L.sum_cols(t_a), t.beta);
        t.s = s_;
        t.e = e_;
        t.hi = zero;
        t.lo = zero;
        for (int64_t k = 0; k < d; ++k) {
          const V rk = V::loadu(t_a + k * W) + L.spread(t.s, k);
          rk.store(t_a + k * W);  // t_a now holds rho
          V ek, xk;
          exp_expm1(two * rk, ek, xk);
          ek.store(L.natural_ptr(EX, k));
          xk.store(t_x + k * W);
          t.hi = at::vec::maximum(t.hi, rk);
          t.lo = at::vec::minimum(t.lo, rk);
        }
      }
      for (int g = 0; g < n; ++g) {  // F4, F5
        const auto& L = Ls[g];
        Nat& t = st[g];
        t.r = half * L.sum_cols(L.buf(sc[g], 2));
        t.k4 = f4(t.m, t.r, t.e, t.eps);
        t.path = f5_path(t.k4.on, t.hi, t.lo);
        const auto [none_on, any_off, direct] = t.path;
        t.e2 = zero;
        if (none_on) {
          for (int64_t k = 0; k < d; ++k)
            fast_exp(nat(L, LAM, k) + L.spread(t.s, k)).store(L.natural_ptr(NS, k));
          continue;
        }
        T *t_a = L.buf(sc[g], 0), *t_l = L.buf(sc[g], 3);
        const V keep = one - t.k4.eta;
        const V log_keep = direct ? zero : (zero - t.k4.eta).log1p();
        const V log_eta = direct ? zero : t.k4.eta.log();
        for (int64_t k = 0; k < d; ++k) {
          const V on_k = L.spread(t.k4.on, k), eta_k = L.spread(t.k4.eta, k);
          V out, log_mix;
          if (direct) {
            const V mix = at::vec::fmadd(eta_k, nat(L, EX, k), L.spread(keep, k));
            out = nat(L, QS, k) * mix.sqrt();
            if (any_off) out = select(on_k, out, fast_exp(nat(L, LAM, k) + L.spread(t.s, k)));
            log_mix = fast_log(mix);
          } else {
            const V lk = L.spread(log_keep, k);
            const V b = L.spread(log_eta, k) + two * V::loadu(t_a + k * W);
            const V tt = (zero - (lk - b).abs()).exp();
            log_mix = at::vec::maximum(lk, b) + tt.log1p();
            const V lq = fast_log(nat(L, QS, k));
            out = select(on_k, lq + half * log_mix, nat(L, LAM, k) + L.spread(t.s, k)).exp();
          }
          out.store(L.natural_ptr(NS, k));
          select(on_k, log_mix, zero).store(t_l + k * W);
        }
      }
      for (int g = 0; g < n; ++g) {  // F6
        const auto& L = Ls[g];
        Nat& t = st[g];
        if (!t.path[0]) t.e2 = zero - half * L.sum_cols(L.buf(sc[g], 3));
        const auto [move, ratio_ok, eta1] = f6(t.k4, t.m, t.r, t.e2, t.eps);
        for (int64_t k = 0; k < d; ++k) {  // the mean
          const V mu = nat(L, MU, k), qm = nat(L, QM, k);
          select(L.spread(move, k), qm + L.spread(eta1, k) * (mu - qm), mu)
              .store(L.natural_ptr(NM, k));
        }
        record(L, t.k4, t.s, t.m, t.r, move, ratio_ok, eta1);
      }
    };
    const auto one_block = [&](auto& L, T* scratch) {
      if constexpr (std::is_same_v<std::decay_t<decltype(L)>, TileLayout<T>>) {
        if (L.natural()) return nat_steps(&L, &scratch, 1);
      }
      const V eps = eps_per_row ? L.row(EPS) : eps_all;
      const V beta = beta_per_row ? L.row(BETA) : beta_all;
      T *mu = L.buf(scratch, 0), *lm = L.buf(scratch, 1), *qm = L.buf(scratch, 2);
      T *qs = L.buf(scratch, 3), *lq = L.buf(scratch, 4), *dl = L.buf(scratch, 5);
      T *rho = L.buf(scratch, 6), *ex = L.buf(scratch, 7);
      L.load(MU, mu);
      L.load(LAM, lm);
      L.load(QM, qm);
      L.load(QS, qs, T(1));
      // F1
      V sum_a = zero, sum_w2 = zero;
      bool ok = true;
      for (int64_t j = 0; j < L.cols(); ++j) {
        ok = ok && q_valid(L.col(qs, j));
        L.set_col(lq, j, fast_log(L.col(qs, j)));
        const V aj = L.col(lm, j) - L.col(lq, j);
        const V dj = L.col(mu, j) - L.col(qm, j);
        const V wj = dj / L.col(qs, j);
        L.set_col(rho, j, aj);
        L.set_col(dl, j, dj);
        sum_a = sum_a + L.keep(j, aj, T(0));
        sum_w2 = sum_w2 + L.keep(j, wj * wj, T(0));
      }
      if (!ok) q_ok.store(false, std::memory_order_relaxed);
      const V m = half * L.sum(sum_w2);
      const auto [s, e] = f2(L.sum(sum_a), beta);
      // F3
      V sum_x = zero, hi = zero, lo = zero;
      for (int64_t j = 0; j < L.cols(); ++j) {
        const V rj = L.col(rho, j) + s;
        L.set_col(rho, j, rj);
        V ej, xj;
        exp_expm1(two * rj, ej, xj);
        L.set_col(ex, j, ej);
        sum_x = sum_x + L.keep(j, xj, T(0));
        hi = at::vec::maximum(hi, L.keep(j, rj, T(0)));
        lo = at::vec::minimum(lo, L.keep(j, rj, T(0)));
      }
      const V r = half * L.sum(sum_x);
      const Eta k4 = f4(m, r, e, eps);
      // F5: log_mix = log((1 - eta) + eta exp(2 rho)), the new std exp(lq + log_mix / 2) where
      // active, exp(lam + s) elsewhere. Where exp(2 rho) is a normal number in every lane the
      // mixture is summed directly (two non-negative terms: no cancellation) and the std is
      // q_std sqrt(mix); otherwise (log-std gaps near the exponent range) the log-space
      // logaddexp of the reference. Lanes of one kind skip the other's work.
      const auto [none_on, any_off, direct] = f5_path(k4.on, L.max(hi), zero - L.max(zero - lo));
      const V on = k4.on, eta = k4.eta;
      V sum_mix = zero;
      if (none_on) {
        for (int64_t j = 0; j < L.cols(); ++j) L.set_col(lq, j, fast_exp(L.col(lm, j) + s));
      } else if (direct) {
        const V keep = one - eta;
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V mix = at::vec::fmadd(eta, L.col(ex, j), keep);
          V out = L.col(qs, j) * mix.sqrt();
          if (any_off) out = select(on, out, fast_exp(L.col(lm, j) + s));
          L.set_col(lq, j, out);  // lq now holds the new std
          sum_mix = sum_mix + L.keep(j, select(on, fast_log(mix), zero), T(0));
        }
      } else {
        const V log_keep = (zero - eta).log1p(), log_eta = eta.log();
        for (int64_t j = 0; j < L.cols(); ++j) {
          const V b = log_eta + two * L.col(rho, j);
          const V t = (zero - (log_keep - b).abs()).exp();
          const V log_mix = at::vec::maximum(log_keep, b) + t.log1p();
          const V out = select(on, L.col(lq, j) + half * log_mix, L.col(lm, j) + s).exp();
          L.set_col(lq, j, out);
          sum_mix = sum_mix + L.keep(j, select(on, log_mix, zero), T(0));
        }
      }
      const V e2 = zero - half * L.sum(sum_mix);
      // F6
      const auto [move, ratio_ok, eta1] = f6(k4, m, r, e2, eps);
      for (int64_t j = 0; j < L.cols(); ++j)
        L.set_col(qm, j, select(move, L.col(qm, j) + eta1 * L.col(dl, j), L.col(mu, j)));
      L.store(qm, NM);
      L.store(lq, NS);
      L.store(ex, EX);
      record(L, k4, s, m, r, move, ratio_ok, eta1);
    };
    for_each_row_group<T>(rows, d, 8, kForwardRowModeMinD<T>, [&](auto* Ls, T** sc, int n) {
      using Layout = std::remove_reference_t<decltype(*Ls)>;
      if constexpr (std::is_same_v<Layout, TileLayout<T>>) {
        bool all_natural = true;
        for (int g = 0; g < n; ++g) all_natural = all_natural && Ls[g].natural();
        if (all_natural) return nat_steps(Ls, sc, n);
      }
      for (int g = 0; g < n; ++g) one_block(Ls[g], sc[g]);
    });
  });
  return {q_ok.load(), {new_mean, new_std, big_e, saved}};
}

// E: the forward's. Returns (grad_mean, grad_lam).
std::vector<at::Tensor> kl_diag_backward(const at::Tensor& g_mean, const at::Tensor& g_std,
                                         const at::Tensor& mean, const at::Tensor& q_mean,
                                         const at::Tensor& q_std, const at::Tensor& new_std,
                                         const at::Tensor& big_e, const at::Tensor& saved,
                                         bool entropy) {
  const int64_t rows = mean.size(0), d = mean.size(1);
  auto grad_mean = at::empty_like(mean);
  auto grad_lam = at::empty_like(mean);
  AT_DISPATCH_FLOATING_TYPES(mean.scalar_type(), "kl_diag_backward", [&] {
    using T = scalar_t;
    using V = Vectorized<T>;
    const T *GM = g_mean.data_ptr<T>(), *GS = g_std.data_ptr<T>(), *MU = mean.data_ptr<T>();
    const T *QM = q_mean.data_ptr<T>(), *QS = q_std.data_ptr<T>(), *NS = new_std.data_ptr<T>();
    const T *EX = big_e.data_ptr<T>(), *SV = saved.data_ptr<T>();
    T *OM = grad_mean.data_ptr<T>(), *OL = grad_lam.data_ptr<T>();
    const V zero(0), one(1), half(0.5), two(2), dd(static_cast<T>(d)), inv_d(T(1) / T(d));
    constexpr int64_t W = lanes<T>();
    // B1 for one vector of elements: (delta, E (1 on inactive rows), y, p, q); x = E - 1: its
    // rounding error, an ulp of max(E, 1), is one of q's size only where E ~ 1, and there v ~ 1
    const auto b1 = [&](const V& mu_j, const V& qm_j, const V& qs_j, const V& e_j, const V& gs_j,
                        const V& ns_j, const V& on, const V& eta) {
      const V big_e = select(on, e_j, one);
      const V x = big_e - one;
      const V y = gs_j * ns_j;
      const V u = qs_j / ns_j;
      const V v = select(on, u * u, one);
      return std::array<V, 5>{mu_j - qm_j, big_e, y, select(on, (eta * big_e) * v, one),
                              (eta * x) * v};
    };
    for_each_row_block<T>(rows, d, 7, [&](auto& L, T* scratch) {
      const V on = L.row(SV) > zero, s = L.row(SV + rows), eta = L.row(SV + 2 * rows);
      const V r = L.row(SV + 3 * rows), c_den = L.row(SV + 4 * rows);
      const V c_num = L.row(SV + 5 * rows), c_mu = L.row(SV + 6 * rows);
      const V eta1 = L.row(SV + 7 * rows);
      // B3: (m_bar, r_bar, shift) from t1_bar and B2's sums over q z and p z (z = y + t1_bar)
      const auto b3 = [&](const V& t1_bar, const V& r_qz, const V& r_pz) {
        const V zeta = half * r_qz - (eta * r) * t1_bar;
        const V den_bar = zero - zeta * c_den;
        const V e_bar = entropy ? zero - zeta * c_num : den_bar;
        const V m_bar = den_bar - t1_bar * (eta1 * eta1);
        const V r_bar = den_bar - eta * t1_bar;
        V shift = e_bar;
        if (entropy) {
          const V sum_rho_bar = r_pz + r_bar * (dd + two * r);
          shift = select(s > zero, sum_rho_bar * inv_d, e_bar);
        }
        return std::array<V, 3>{m_bar, r_bar, shift};
      };
      if (L.natural()) {
        // tiles (AVX-512): B1, B2's products and B4 on the tensor's own layout, per-row values
        // spread to it; B2's row sums from scratch (TileLayout::sum_cols)
        T *t_mu = L.buf(scratch, 0), *qq = L.buf(scratch, 1), *pp = L.buf(scratch, 2);
        T* yy = L.buf(scratch, 3);
        for (int64_t k = 0; k < d; ++k) {  // B1
          const auto [dj, big_e, y, p, q] =
              b1(V::loadu(L.natural_ptr(MU, k)), V::loadu(L.natural_ptr(QM, k)),
                 V::loadu(L.natural_ptr(QS, k)), V::loadu(L.natural_ptr(EX, k)),
                 V::loadu(L.natural_ptr(GS, k)), V::loadu(L.natural_ptr(NS, k)),
                 L.spread(on, k), L.spread(eta, k));
          (V::loadu(L.natural_ptr(GM, k)) * dj).store(t_mu + k * W);
          q.store(qq + k * W);
          p.store(pp + k * W);
          y.store(yy + k * W);
        }
        const V t1_bar = c_mu * L.sum_cols(t_mu);
        for (int64_t k = 0; k < d; ++k) {  // B2: q z and p z
          const V z = V::loadu(yy + k * W) + L.spread(t1_bar, k);
          (V::loadu(qq + k * W) * z).store(qq + k * W);
          (V::loadu(pp + k * W) * z).store(pp + k * W);
        }
        const auto [m_bar, r_bar, shift] = b3(t1_bar, L.sum_cols(qq), L.sum_cols(pp));
        for (int64_t k = 0; k < d; ++k) {  // B4
          const V big_e = select(L.spread(on, k), V::loadu(L.natural_ptr(EX, k)), one);
          const V rho_bar = V::loadu(pp + k * W) + L.spread(r_bar, k) * big_e;
          (rho_bar - L.spread(shift, k)).store(L.natural_ptr(OL, k));
          const V qs_k = V::loadu(L.natural_ptr(QS, k));
          const V dj = V::loadu(L.natural_ptr(MU, k)) - V::loadu(L.natural_ptr(QM, k));
          (L.spread(eta1, k) * V::loadu(L.natural_ptr(GM, k)) +
           L.spread(m_bar, k) * ((dj / qs_k) / qs_k))
              .store(L.natural_ptr(OM, k));
        }
        return;
      }
      T *gm = L.buf(scratch, 0), *gs = L.buf(scratch, 1), *mu = L.buf(scratch, 2);
      T *ex = L.buf(scratch, 3), *qm = L.buf(scratch, 4), *qs = L.buf(scratch, 5);
      T* ns = L.buf(scratch, 6);
      L.load(GM, gm);
      L.load(GS, gs);
      L.load(MU, mu);
      L.load(EX, ex, T(1));
      L.load(QM, qm);
      L.load(QS, qs, T(1));
      L.load(NS, ns, T(1));
      // B1, and B2's first sum
      V r_mu = zero;
      for (int64_t j = 0; j < L.cols(); ++j) {
        const auto [dj, big_e, y, p, q] = b1(L.col(mu, j), L.col(qm, j), L.col(qs, j),
                                             L.col(ex, j), L.col(gs, j), L.col(ns, j), on, eta);
        r_mu = r_mu + L.keep(j, L.col(gm, j) * dj, T(0));
        L.set_col(mu, j, dj);     // mu now holds delta
        L.set_col(ex, j, big_e);  // E, 1 on inactive rows
        L.set_col(gs, j, y);      // g_std now holds y
        L.set_col(ns, j, p);      // new_std now holds p
        L.set_col(qm, j, q);      // q_mean now holds q
      }
      const V t1_bar = c_mu * L.sum(r_mu);
      // B2: q z and p z (z = y + t1_bar)
      V r_qz = zero, r_pz = zero;
      for (int64_t j = 0; j < L.cols(); ++j) {
        const V z = L.col(gs, j) + t1_bar;
        const V pz = L.col(ns, j) * z;
        r_qz = r_qz + L.keep(j, L.col(qm, j) * z, T(0));
        r_pz = r_pz + L.keep(j, pz, T(0));
        L.set_col(ns, j, pz);  // new_std now holds p z
      }
      const auto [m_bar, r_bar, shift] = b3(t1_bar, L.sum(r_qz), L.sum(r_pz));
      // B4
      for (int64_t j = 0; j < L.cols(); ++j) {
        const V rho_bar = L.col(ns, j) + r_bar * L.col(ex, j);
        L.set_col(ex, j, rho_bar - shift);
        const V qsj = L.col(qs, j);
        L.set_col(mu, j, eta1 * L.col(gm, j) + m_bar * ((L.col(mu, j) / qsj) / qsj));
      }
      L.store(mu, OM);
      L.store(ex, OL);
    });
  });
  return {grad_mean, grad_lam};
}

// log(x) of a contiguous tensor by fast_log (for the tests of its accuracy)
at::Tensor fast_log_tensor(const at::Tensor& t) {
  auto out = at::empty_like(t);
  AT_DISPATCH_FLOATING_TYPES(t.scalar_type(), "fast_log", [&] {
    using V = Vectorized<scalar_t>;
    const int64_t n = t.numel(), w = V::size();
    const scalar_t* src = t.data_ptr<scalar_t>();
    scalar_t* dst = out.data_ptr<scalar_t>();
    for (int64_t i = 0; i < n; i += w) {
      const int k = static_cast<int>(std::min<int64_t>(w, n - i));
      fast_log(V::loadu(src + i, k)).store(dst + i, k);
    }
  });
  return out;
}

// (exp(t), expm1(t)) of a contiguous tensor by exp_expm1 (for the tests of its accuracy)
std::vector<at::Tensor> exp_expm1_tensor(const at::Tensor& t) {
  auto e = at::empty_like(t), x = at::empty_like(t);
  AT_DISPATCH_FLOATING_TYPES(t.scalar_type(), "exp_expm1", [&] {
    using V = Vectorized<scalar_t>;
    const int64_t n = t.numel(), w = V::size();
    const scalar_t* src = t.data_ptr<scalar_t>();
    scalar_t *pe = e.data_ptr<scalar_t>(), *px = x.data_ptr<scalar_t>();
    for (int64_t i = 0; i < n; i += w) {
      const int k = static_cast<int>(std::min<int64_t>(w, n - i));
      V ev, xv;
      exp_expm1(V::loadu(src + i, k), ev, xv);
      ev.store(pe + i, k);
      xv.store(px + i, k);
    }
  });
  return {e, x};
}

}  // namespace projection_layers
