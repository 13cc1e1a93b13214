// Python bindings of the fused CPU kernels (loaded by projection_layers/_kernels.py).
#include <torch/extension.h>

#include "kernels.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  using namespace projection_layers;
  m.def("entropy_diag_forward", &entropy_diag_forward, "Prop. 1/2 diagonal: (lam, bound rows or empty, bound, offset, equality) -> (std, active)");
  m.def("entropy_diag_backward", &entropy_diag_backward, "gradient w.r.t. lam");
  m.def("entropy_diag_node", &entropy_diag_node,
        "the std of entropy_diag_forward as a C++ autograd node (exact double backward)");
  m.def("softmax_projection_forward", &softmax_projection_forward,
        "Sec. 6: (logits, beta rows or empty, beta, alpha cap) -> (out, stats [4, rows]: alpha, "
        "gap, max, log sum exp)");
  m.def("softmax_projection_backward", &softmax_projection_backward,
        "(grad out, logits, stats) -> gradient w.r.t. the logits");
  m.def("softmax_min_entropy", &softmax_min_entropy, "min over rows of H(softmax(logits))");
  m.def("softmax_projected_logits", &softmax_projected_logits,
        "(logits, beta, alpha cap) -> logits itself if H >= beta in every row, else Sec. 6's out");
  m.def("softmax_exact_forward", &softmax_exact_forward,
        "exact Sec. 6: (logits, beta rows or empty, beta, newton steps) -> (out, log_r, v, slope)");
  m.def("softmax_exact_backward", &softmax_exact_backward,
        "(grad out, grad v rows or empty, out, log_r, v, slope) -> (grad logits, grad beta)");
  m.def("kl_diag_forward", &kl_diag_forward,
        "Sec. 3 diagonal: (mean, lam, q_mean, q_std, eps rows or empty, eps, beta rows or empty, "
        "beta, entropy) -> (q_std > 0 and finite, [mean, std, E = exp(2 rho), saved [9, rows]])");
  m.def("kl_diag_node", &kl_diag_node,
        "kl_diag_forward as a C++ autograd node: (mean, lam, q_mean, q_std, eps rows or empty, "
        "eps, beta rows or empty, beta, entropy, q name for errors or None, second_order) -> "
        "[mean, std, saved [9, rows]]");
  m.def("kl_diag_backward", &kl_diag_backward,
        "(g_mean, g_std, mean, q_mean, q_std, new std, E, saved, entropy) -> (g_mean, g_lam)");
  m.def("exp_expm1", &exp_expm1_tensor, "(exp(t), expm1(t)) of a contiguous tensor (tests)");
  m.def("fast_log", &fast_log_tensor, "log of a contiguous tensor as the kernels take it (tests)");
  m.def("kl_diag_exact_root", &kl_diag_exact_root,
        "exact Sec. 3 diagonal root: (log_lam [k, d], c1 [k], target [k], eta_lo [k], "
        "newton steps, correct) -> (log_eta, log_gamma, dlog [k, d], dc) and, if correct, "
        "(z [k, d], a [k, d], s [k, d], k_delta): the terms of the differentiable correction");
}
