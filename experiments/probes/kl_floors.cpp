// Lower bounds for the diagonal entropy+KL layer's speed (experiments/bench_kl_floors.py): two
// C++ autograd nodes with the layer's interface (mean, lam, q_mean, q_std) -> (new mean, new std,
// a record), float32 [rows, d], that each do strictly less than the layer (csrc/kl_diag.cpp).
//
// interface_floor: no input read, no arithmetic. The forward writes its two outputs once
//   (zeros) and allocates the [9, rows] record, saving what the layer saves (but E); the
//   backward writes two zero gradients. Its cost is what any fused layer with this interface
//   pays to torch's autograd and allocator.
// arithmetic_floor: the layer's per-element arithmetic at the layer's precision, one pass each
//   way (the forward's 4 vectors per iteration, so that their chains overlap): forward
//   rho = lam - log q_std + s, w = (mu - q_mean) / q_std, exp(2 rho) and expm1(2 rho)
//   (exp_expm1), the mixture's square root and log; backward
//   (q_std / new_std)^2 and ((mu - q_mean) / q_std) / q_std with the products around them. The
//   per-row values are constants (no row logic, no record) and the row sums are running vector
//   sums over all elements (fewer operations than a row sum). Its outputs are checked against
//   these formulas in tests/test_bench_kl_floors.py, so none of it is optimised away.
#include <torch/extension.h>

#include <algorithm>
#include <cstdint>

#include "../../projection_layers/csrc/vmath.h"

namespace {

using projection_layers::exp_expm1;
using projection_layers::fast_log;
using V = at::vec::Vectorized<float>;
constexpr int kW = V::size();
constexpr int kUnroll = 4;  // independent vectors per iteration: their chains overlap

// the constants standing in for the per-row values
constexpr float kShift = 0.01f, kEta = 0.3f, kEta1 = 0.9f;  // s, eta2 (F4), eta1 (F6)
constexpr float kT1Bar = 0.05f, kRBar = 0.2f, kLamShift = 0.01f, kMBar = 0.4f;  // B3's

void check(const at::Tensor& t, const char* name, const at::Tensor& like) {
  TORCH_CHECK(t.scalar_type() == at::kFloat && t.dim() == 2 && t.is_contiguous() && t.is_cpu(),
              name, " must be a contiguous float32 CPU tensor [rows, d]");
  TORCH_CHECK(t.sizes() == like.sizes(), name, " must have the shape of mean");
}

struct Sums {
  V w2{0.f}, x{0.f}, log{0.f};  // of w^2, expm1(2 rho), log mix
};

// kUnroll vectors of the forward from the pointers on, staged (all loads, then each step for all
// of them, then the stores): with the steps of one vector followed by its stores, the compiler
// cannot move the next vector's loads above them (the pointers may alias), and the pass took
// 1.5x as long.
PL_ALWAYS_INLINE void forward_block(const float* MU, const float* LA, const float* QM,
                                    const float* QS, float* NM, float* NS, float* EX, Sums& sums) {
  const V s(kShift), two(2.f), eta(kEta), keep(1.f - kEta), eta1(kEta1);
  V qs[kUnroll], mu[kUnroll], qm[kUnroll], la[kUnroll], w[kUnroll], rho[kUnroll];
  V e[kUnroll], x[kUnroll], mix[kUnroll];
#pragma GCC unroll 4
  for (int u = 0; u < kUnroll; ++u) {
    qs[u] = V::loadu(QS + u * kW);
    mu[u] = V::loadu(MU + u * kW);
    qm[u] = V::loadu(QM + u * kW);
    la[u] = V::loadu(LA + u * kW);
  }
#pragma GCC unroll 4
  for (int u = 0; u < kUnroll; ++u) {
    w[u] = (mu[u] - qm[u]) / qs[u];
    rho[u] = la[u] - fast_log(qs[u]) + s;
  }
#pragma GCC unroll 4
  for (int u = 0; u < kUnroll; ++u) {
    exp_expm1(two * rho[u], e[u], x[u]);
    mix[u] = at::vec::fmadd(eta, e[u], keep);
  }
#pragma GCC unroll 4
  for (int u = 0; u < kUnroll; ++u) {
    (qs[u] * mix[u].sqrt()).store(NS + u * kW);
    e[u].store(EX + u * kW);
    at::vec::fmadd(eta1, mu[u] - qm[u], qm[u]).store(NM + u * kW);
  }
  static_assert(kUnroll == 4, "the sums below add four vectors");
  sums.log = sums.log + ((fast_log(mix[0]) + fast_log(mix[1])) +
                         (fast_log(mix[2]) + fast_log(mix[3])));
  for (int u = kUnroll - 1; u >= 0; --u) sums.w2 = at::vec::fmadd(w[u], w[u], sums.w2);
  sums.x = sums.x + ((x[0] + x[1]) + (x[2] + x[3]));
}

// the last n < kUnroll W elements, padded so that the padding adds nothing to the sums (mu =
// q_mean = 0, q_std = 1, lam = -s: w = 0, rho = 0, mix = 1). Out of line: inlined, its copy of
// the block made the main loop 10% slower.
__attribute__((noinline)) void forward_tail(int64_t n, const float* MU, const float* LA,
                                            const float* QM, const float* QS, float* NM,
                                            float* NS, float* EX, Sums& sums) {
  constexpr int kBlock = kUnroll * kW;
  float mu[kBlock], la[kBlock], qm[kBlock], qs[kBlock], nm[kBlock], ns[kBlock], ex[kBlock];
  std::fill_n(mu, kBlock, 0.f);
  std::fill_n(la, kBlock, -kShift);
  std::fill_n(qm, kBlock, 0.f);
  std::fill_n(qs, kBlock, 1.f);
  std::copy_n(MU, n, mu);
  std::copy_n(LA, n, la);
  std::copy_n(QM, n, qm);
  std::copy_n(QS, n, qs);
  forward_block(mu, la, qm, qs, nm, ns, ex, sums);
  std::copy_n(nm, n, NM);
  std::copy_n(ns, n, NS);
  std::copy_n(ex, n, EX);
}

// forward of arithmetic_floor: (new_mean, new_std, E, sums [3, W]: of w^2, expm1(2 rho), log mix)
std::vector<at::Tensor> arithmetic_forward(const at::Tensor& mean, const at::Tensor& lam,
                                           const at::Tensor& q_mean, const at::Tensor& q_std) {
  const int64_t n = mean.numel();
  auto new_mean = at::empty_like(mean), new_std = at::empty_like(mean);
  auto big_e = at::empty_like(mean);
  auto out_sums = at::empty({3, kW}, mean.options());
  const float *MU = mean.data_ptr<float>(), *LA = lam.data_ptr<float>();
  const float *QM = q_mean.data_ptr<float>(), *QS = q_std.data_ptr<float>();
  float *NM = new_mean.data_ptr<float>(), *NS = new_std.data_ptr<float>();
  float* EX = big_e.data_ptr<float>();
  Sums sums;
  int64_t i = 0;
  for (; i + kUnroll * kW <= n; i += kUnroll * kW)
    forward_block(MU + i, LA + i, QM + i, QS + i, NM + i, NS + i, EX + i, sums);
  if (i < n) forward_tail(n - i, MU + i, LA + i, QM + i, QS + i, NM + i, NS + i, EX + i, sums);
  float* S = out_sums.data_ptr<float>();
  sums.w2.store(S);
  sums.x.store(S + kW);
  sums.log.store(S + 2 * kW);
  return {new_mean, new_std, big_e, out_sums};
}

// backward of arithmetic_floor: (grad_mean, grad_lam)
std::vector<at::Tensor> arithmetic_backward(const at::Tensor& g_mean, const at::Tensor& g_std,
                                            const at::Tensor& mean, const at::Tensor& q_mean,
                                            const at::Tensor& q_std, const at::Tensor& new_std,
                                            const at::Tensor& big_e) {
  const int64_t n = mean.numel();
  auto grad_mean = at::empty_like(mean), grad_lam = at::empty_like(mean);
  const float *GM = g_mean.data_ptr<float>(), *GS = g_std.data_ptr<float>();
  const float *MU = mean.data_ptr<float>(), *QM = q_mean.data_ptr<float>();
  const float *QS = q_std.data_ptr<float>(), *NS = new_std.data_ptr<float>();
  const float* EX = big_e.data_ptr<float>();
  float *OM = grad_mean.data_ptr<float>(), *OL = grad_lam.data_ptr<float>();
  const V eta(kEta), t1_bar(kT1Bar), r_bar(kRBar), shift(kLamShift), eta1(kEta1), m_bar(kMBar);
  for (int64_t i = 0; i < n; i += kW) {
    const int count = static_cast<int>(std::min<int64_t>(kW, n - i));
    const V qs = V::loadu(QS + i, count), ns = V::loadu(NS + i, count);
    const V e = V::loadu(EX + i, count);
    const V delta = V::loadu(MU + i, count) - V::loadu(QM + i, count);
    const V u = qs / ns;
    const V z = at::vec::fmadd(V::loadu(GS + i, count), ns, t1_bar);
    const V p = (eta * e) * (u * u);
    (at::vec::fmadd(p, z, r_bar * e) - shift).store(OL + i, count);
    at::vec::fmadd(eta1, V::loadu(GM + i, count), m_bar * ((delta / qs) / qs))
        .store(OM + i, count);
  }
  return {grad_mean, grad_lam};
}

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

struct InterfaceFloor : public torch::autograd::Function<InterfaceFloor> {
  static variable_list forward(AutogradContext* ctx, const at::Tensor& mean, const at::Tensor& lam,
                               const at::Tensor& q_mean, const at::Tensor& q_std) {
    auto new_mean = at::zeros_like(mean), new_std = at::zeros_like(mean);
    auto record = at::empty({9, mean.size(0)}, mean.options());
    ctx->save_for_backward({mean, lam, q_mean, q_std, new_std, record});
    ctx->mark_non_differentiable({record});
    ctx->set_materialize_grads(false);
    return {new_mean, new_std, record};
  }
  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    return {at::zeros_like(saved[0]), at::zeros_like(saved[0]), at::Tensor(), at::Tensor()};
  }
};

struct ArithmeticFloor : public torch::autograd::Function<ArithmeticFloor> {
  static variable_list forward(AutogradContext* ctx, const at::Tensor& mean, const at::Tensor& lam,
                               const at::Tensor& q_mean, const at::Tensor& q_std) {
    auto outs = arithmetic_forward(mean, lam, q_mean, q_std);
    ctx->save_for_backward({mean, q_mean, q_std, outs[1], outs[2]});
    ctx->mark_non_differentiable({outs[3]});
    ctx->set_materialize_grads(false);
    return {outs[0], outs[1], outs[3]};
  }
  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    auto g = arithmetic_backward(grads[0].contiguous(), grads[1].contiguous(), saved[0], saved[1],
                                 saved[2], saved[3], saved[4]);
    return {g[0], g[1], at::Tensor(), at::Tensor()};
  }
};

std::vector<at::Tensor> checked(const at::Tensor& mean, const at::Tensor& lam,
                                const at::Tensor& q_mean, const at::Tensor& q_std,
                                bool arithmetic) {
  check(mean, "mean", mean);
  check(lam, "lam", mean);
  check(q_mean, "q_mean", mean);
  check(q_std, "q_std", mean);
  return arithmetic ? ArithmeticFloor::apply(mean, lam, q_mean, q_std)
                    : InterfaceFloor::apply(mean, lam, q_mean, q_std);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def(
      "interface_floor",
      [](const at::Tensor& m, const at::Tensor& l, const at::Tensor& qm, const at::Tensor& qs) {
        return checked(m, l, qm, qs, false);
      },
      "zero-work node with the KL layer's interface: (zeros, zeros, record)");
  m.def(
      "arithmetic_floor",
      [](const at::Tensor& m, const at::Tensor& l, const at::Tensor& qm, const at::Tensor& qs) {
        return checked(m, l, qm, qs, true);
      },
      "node with the KL layer's per-element arithmetic only: (new mean, new std, sums [3, W])");
  m.def("arithmetic_forward", &arithmetic_forward, "(new mean, new std, E, sums [3, W])");
  m.def("arithmetic_backward", &arithmetic_backward, "(grad mean, grad lam)");
  py::dict constants;  // the per-row stand-ins, for the tests of the formulas
  constants["s"] = kShift;
  constants["eta"] = kEta;
  constants["eta1"] = kEta1;
  constants["t1_bar"] = kT1Bar;
  constants["r_bar"] = kRBar;
  constants["lam_shift"] = kLamShift;
  constants["m_bar"] = kMBar;
  m.attr("constants") = constants;
}
