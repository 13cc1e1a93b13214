// Autograd nodes written in C++, for layers whose per-call cost is dominated by a Python
// torch.autograd.Function (~20 us per forward + backward) at the batch sizes of RL.
#include <torch/extension.h>

#include <optional>
#include <string>

#include "kernels.h"

namespace projection_layers {

namespace {

// Prop. 1/2 (diagonal): std = exp(lam + s(lam)). Backward, with v = g std:
// dlam = v - mean(v) active. Where a graph of the backward is wanted (double backward), the same
// formula in ATen ops, through the saved output std: exact, since the shift is piecewise linear
// in lam and `active` is constant on each piece.
struct EntropyDiagNode : public torch::autograd::Function<EntropyDiagNode> {
  static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& lam,
                            const at::Tensor& bound_rows, double bound, double offset,
                            bool equality) {
    auto outs = entropy_diag_forward(lam.contiguous(), bound_rows, bound, offset, equality);
    ctx->save_for_backward({outs[0], outs[1]});
    return outs[0];
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor& std_out = saved[0];
    const at::Tensor& active = saved[1];
    at::Tensor g_lam;
    if (at::GradMode::is_enabled()) {
      const at::Tensor v = grads[0] * std_out;
      g_lam = v - v.mean(-1, true) * active.unsqueeze(-1);
    } else {
      g_lam = entropy_diag_backward(grads[0].contiguous(), std_out, active);
    }
    return {g_lam, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

// A Python callable kept by a node (in its saved_data, as a capsule); released under the GIL.
struct PyCallable : torch::CustomClassHolder {
  py::object fn;
  explicit PyCallable(py::object f) : fn(std::move(f)) {}
  ~PyCallable() override {
    if (!Py_IsInitialized()) {  // a graph outlived the interpreter: nothing left to release
      fn.release();
      return;
    }
    py::gil_scoped_acquire gil;
    fn = py::object();
  }
};

// The diagonal KL projections of Sec. 3 (csrc/kl_diag.cpp) as one node: (new_mean, new_std, the
// per-row record). Gradients flow to the mean and lam only (the callers check that q, eps and
// beta need none). Where a graph of the backward is wanted (TRPO's Fisher-vector products), the
// backward calls second_order(mean, lam, g_mean, g_std, need_mean, need_lam) -> (g_mean, g_lam),
// which differentiates the reference graph with create_graph (its derivatives are those of the
// reference implementation).
struct KLDiagNode : public torch::autograd::Function<KLDiagNode> {
  static torch::autograd::variable_list forward(
      torch::autograd::AutogradContext* ctx, const at::Tensor& mean, const at::Tensor& lam,
      const at::Tensor& q_mean, const at::Tensor& q_std, const at::Tensor& eps_rows, double eps,
      const at::Tensor& beta_rows, double beta, bool entropy, std::optional<std::string> q_name,
      py::object second_order) {
    auto [q_ok, outs] =
        kl_diag_forward(mean, lam, q_mean, q_std, eps_rows, eps, beta_rows, beta, entropy);
    if (!q_ok && q_name) {  // the eager path's error (it names the bad entries)
      py::module_::import("projection_layers.validation")
          .attr("raise_bad_diagonal")(*q_name, q_std);
      throw std::logic_error("raise_bad_diagonal returned");  // unreachable
    }
    ctx->save_for_backward({mean, lam, q_mean, q_std, outs[1], outs[2], outs[3]});
    ctx->saved_data["entropy"] = entropy;
    ctx->saved_data["second_order"] =
        c10::IValue::make_capsule(c10::make_intrusive<PyCallable>(std::move(second_order)));
    ctx->mark_non_differentiable({outs[3]});
    ctx->set_materialize_grads(false);  // no zero gradient for the record ([9, rows])
    return {outs[0], outs[1], outs[3]};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &mean = saved[0], &lam = saved[1];
    const at::Tensor g_mean = grads[0].defined() ? grads[0] : at::zeros_like(mean);
    const at::Tensor g_std = grads[1].defined() ? grads[1] : at::zeros_like(mean);
    at::Tensor g_m, g_l;
    if (at::GradMode::is_enabled()) {
      const auto holder = c10::static_intrusive_pointer_cast<PyCallable>(
          ctx->saved_data["second_order"].toCapsule());
      py::gil_scoped_acquire gil;
      const py::tuple out = holder->fn(mean, lam, g_mean, g_std, ctx->needs_input_grad(0),
                                       ctx->needs_input_grad(1));
      if (!out[0].is_none()) g_m = out[0].cast<at::Tensor>();
      if (!out[1].is_none()) g_l = out[1].cast<at::Tensor>();
    } else {
      auto g = kl_diag_backward(g_mean.contiguous(), g_std.contiguous(), mean, saved[2], saved[3],
                                saved[4], saved[5], saved[6], ctx->saved_data["entropy"].toBool());
      g_m = g[0];
      g_l = g[1];
    }
    torch::autograd::variable_list result(11);
    result[0] = g_m;
    result[1] = g_l;
    return result;
  }
};

}  // namespace

at::Tensor entropy_diag_node(const at::Tensor& lam, const at::Tensor& bound_rows, double bound,
                             double offset, bool equality) {
  return EntropyDiagNode::apply(lam, bound_rows, bound, offset, equality);
}

std::vector<at::Tensor> kl_diag_node(const at::Tensor& mean, const at::Tensor& lam,
                                     const at::Tensor& q_mean, const at::Tensor& q_std,
                                     const at::Tensor& eps_rows, double eps,
                                     const at::Tensor& beta_rows, double beta, bool entropy,
                                     std::optional<std::string> q_name, py::object second_order) {
  return KLDiagNode::apply(mean, lam, q_mean, q_std, eps_rows, eps, beta_rows, beta, entropy,
                           std::move(q_name), std::move(second_order));
}

}  // namespace projection_layers
