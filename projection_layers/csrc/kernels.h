// The entry points of the fused CPU kernels (defined in the other sources of csrc), for the
// Python bindings (module.cpp) and the autograd nodes (autograd_nodes.cpp).
#pragma once

#include <torch/extension.h>

#include <optional>
#include <string>
#include <tuple>
#include <vector>

namespace projection_layers {
std::vector<at::Tensor> entropy_diag_forward(const at::Tensor&, const at::Tensor&, double, double,
                                             bool);
at::Tensor entropy_diag_backward(const at::Tensor&, const at::Tensor&, const at::Tensor&);
at::Tensor entropy_diag_node(const at::Tensor&, const at::Tensor&, double, double, bool);
std::vector<at::Tensor> kl_diag_node(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                     const at::Tensor&, const at::Tensor&, double,
                                     const at::Tensor&, double, bool, std::optional<std::string>,
                                     py::object);
std::vector<at::Tensor> softmax_projection_forward(const at::Tensor&, const at::Tensor&, double,
                                                   double);
at::Tensor softmax_projection_backward(const at::Tensor&, const at::Tensor&, const at::Tensor&);
std::tuple<bool, std::vector<at::Tensor>> kl_diag_forward(const at::Tensor&, const at::Tensor&,
                                                          const at::Tensor&, const at::Tensor&,
                                                          const at::Tensor&, double,
                                                          const at::Tensor&, double, bool);
std::vector<at::Tensor> kl_diag_backward(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                         const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                         const at::Tensor&, const at::Tensor&, bool);
std::vector<at::Tensor> softmax_exact_forward(const at::Tensor&, const at::Tensor&, double,
                                              int64_t);
std::vector<at::Tensor> softmax_exact_backward(const at::Tensor&, const at::Tensor&,
                                               const at::Tensor&, const at::Tensor&,
                                               const at::Tensor&, const at::Tensor&);
std::vector<at::Tensor> kl_diag_exact_root(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                           const at::Tensor&, int64_t, bool);
std::vector<at::Tensor> exp_expm1_tensor(const at::Tensor&);
at::Tensor fast_log_tensor(const at::Tensor&);
double softmax_min_entropy(const at::Tensor&);
at::Tensor softmax_projected_logits(const at::Tensor&, double, double);
}  // namespace projection_layers
