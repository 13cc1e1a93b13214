// Autograd nodes written in C++, for layers whose per-call cost is dominated by a Python
// torch.autograd.Function (~20 us per forward + backward) at the batch sizes of RL.
#include <torch/extension.h>

namespace projection_layers {

std::vector<at::Tensor> entropy_diag_forward(const at::Tensor&, const at::Tensor&, double, double,
                                             bool);
at::Tensor entropy_diag_backward(const at::Tensor&, const at::Tensor&, const at::Tensor&);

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

}  // namespace

at::Tensor entropy_diag_node(const at::Tensor& lam, const at::Tensor& bound_rows, double bound,
                             double offset, bool equality) {
  return EntropyDiagNode::apply(lam, bound_rows, bound, offset, equality);
}

}  // namespace projection_layers
