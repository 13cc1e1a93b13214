"""The fused CPU kernels: built on this machine, and equal to the eager paths in both layouts.

The kernels work on tiles of W rows for short rows and along each row for long ones
(projection_layers/csrc/layout.h), with W = 8 or 16 (float32) and 4 or 8 (float64); the sizes
below cover both layouts, full and partial tiles, and tail columns for every W.
"""

import math

import pytest
import torch

from projection_layers import _kernels, set_validate_args
from projection_layers import functional as PF
from projection_layers.gaussian import kl_parts_log_std

SIZES = [1, 2, 3, 7, 8, 9, 15, 16, 17, 31, 32, 33, 63, 64, 65, 100, 129]
ROWS = 37  # not a multiple of any W: the last tile is partial


def test_the_kernels_build_here():
    # CI must exercise the kernels, not silently fall back to eager ops
    assert _kernels.kernels_for(torch.zeros(1)) is not None


def test_a_failed_build_warns_and_falls_back():
    with pytest.warns(RuntimeWarning, match="could not be built"):
        assert _kernels.build(("no_such_file.cpp",), name="projection_layers_missing") is None


def _layer_outputs(d, dtype):
    """Values and gradients of the soft-max, entropy and entropy+KL layers (the current path)."""
    (mean, lam, q_mean, q_std), (g_mean, g_std) = _kl_inputs(d, dtype, seed=7)
    m, lm = mean.clone().requires_grad_(), lam.clone().requires_grad_()
    eps = torch.linspace(0.02, 0.4, ROWS, dtype=dtype) * d
    kl = PF.entropy_kl_projection(m, lm, q_mean, q_std, eps, 0.5 * eps)
    ent = PF.entropy_projection_diag(lm, 0.1 * d)
    soft = PF.softmax_entropy_projection(3 * lm, 0.5 * math.log(max(d, 2)) if d > 1 else 0.0)
    outs = [*kl, ent, soft]
    grads = torch.autograd.grad(outs, (m, lm), [g_mean, g_std, g_std, g_std])
    return [o.detach() for o in outs] + list(grads)


@pytest.mark.parametrize("isa", ["AVX2", "DEFAULT"])
def test_the_kernels_build_and_agree_for_other_instruction_sets(isa, monkeypatch):
    # users' CPUs may lack AVX-512 (or be ARM: generic code), and those builds take other code
    # paths (no natural tile layout, at::vec's exp and log): build each and compare with eager
    if isa == "AVX2" and torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"):
        pytest.skip("this CPU has no AVX2")
    module = _kernels.build(name="projection_layers_isa_check", isa=isa)
    assert module is not None
    for d in (1, 6, 17, 64, 65):
        for dtype in (torch.float32, torch.float64):
            with monkeypatch.context() as mp:
                mp.setattr(_kernels, "_load", lambda: module)
                fused = _layer_outputs(d, dtype)
            with monkeypatch.context() as mp:
                mp.setattr(_kernels, "_ENABLED", False)
                eager = _layer_outputs(d, dtype)
            for k, e in zip(fused, eager, strict=True):
                tol = 1e-10 if dtype == torch.float64 else 1e-4
                torch.testing.assert_close(
                    k, e, rtol=tol, atol=tol * max(1.0, float(e.abs().max()))
                )


def test_build_rejects_an_unknown_instruction_set():
    with pytest.raises(ValueError, match="isa must be one of"):
        _kernels.build(isa="SSE2")


def test_kernels_are_skipped_for_other_devices_dtypes_and_when_disabled(monkeypatch):
    assert _kernels.kernels_for(torch.zeros(1, dtype=torch.float16)) is None
    assert _kernels.kernels_for(torch.zeros(1, device="meta")) is None
    monkeypatch.setattr(_kernels, "_ENABLED", None)  # read the variable again
    monkeypatch.setenv("PROJECTION_LAYERS_KERNELS", "0")
    assert _kernels.kernels_for(torch.zeros(1)) is None
    monkeypatch.setenv("PROJECTION_LAYERS_KERNELS", "1")
    assert _kernels.kernels_for(torch.zeros(1)) is None  # read once: still off
    _kernels.set_enabled(True)
    assert _kernels.kernels_for(torch.zeros(1)) is not None
    _kernels.set_enabled(None)
    assert _kernels.kernels_for(torch.zeros(1)) is not None  # re-read: "1"


def _value_and_grad(fn, x, g):
    x = x.detach().clone().requires_grad_(True)
    y = fn(x)
    (gx,) = torch.autograd.grad(y, x, g)
    return y.detach(), gx


def _both_paths(fn, x, g, monkeypatch):
    kernel = _value_and_grad(fn, x, g)
    with monkeypatch.context() as m:
        m.setattr(_kernels, "_ENABLED", False)
        eager = _value_and_grad(fn, x, g)
    return kernel, eager


def _assert_close(kernel, eager, dtype):
    (y_k, g_k), (y_e, g_e) = kernel, eager
    assert torch.isfinite(y_k).all() and torch.isfinite(g_k).all()
    if dtype == torch.float64:
        torch.testing.assert_close(y_k, y_e, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(
            g_k, g_e, rtol=1e-9, atol=1e-9 * max(1.0, float(g_e.abs().max()))
        )
    else:  # different summation orders; the gradient tolerance scales with its magnitude
        torch.testing.assert_close(y_k, y_e, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(
            g_k, g_e, rtol=1e-4, atol=1e-4 * max(1.0, float(g_e.abs().max()))
        )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", SIZES)
def test_softmax_kernel_matches_eager(n, dtype, monkeypatch):
    gen = torch.Generator().manual_seed(n)
    z = (torch.randn(ROWS, n, generator=gen, dtype=torch.float64) * 3).to(dtype)
    g = torch.randn(ROWS, n, generator=gen, dtype=torch.float64).to(dtype)
    # one bound per row: about half of the rows active
    beta = (torch.rand(ROWS, generator=gen, dtype=torch.float64) * math.log(n)).to(dtype)
    kernel, eager = _both_paths(lambda x: PF.softmax_entropy_projection(x, beta), z, g, monkeypatch)
    _assert_close(kernel, eager, dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [2, 6, 17, 64, 300])
def test_exact_softmax_layer_uses_the_kernel_and_matches_eager(n, dtype, monkeypatch):
    gen = torch.Generator().manual_seed(n)
    z = (torch.randn(ROWS, n, generator=gen, dtype=torch.float64) * 3).to(dtype)
    g = torch.randn(ROWS, n, generator=gen, dtype=torch.float64).to(dtype)
    beta = (torch.rand(ROWS, generator=gen, dtype=torch.float64) * math.log(n)).to(dtype)

    def run():
        x, b = z.clone().requires_grad_(), beta.clone().requires_grad_()
        out = PF.softmax_entropy_projection(x, b, exact=True)
        return [out.detach(), *torch.autograd.grad(out, (x, b), g)]  # bounds get gradients too

    kernel = run()
    with monkeypatch.context() as m:
        m.setattr(_kernels, "_ENABLED", False)
        eager = run()
    for k, e in zip(kernel, eager, strict=True):
        assert torch.isfinite(k).all()
        rtol = 1e-9 if dtype == torch.float64 else 1e-4
        torch.testing.assert_close(k, e, rtol=rtol, atol=rtol * max(1.0, float(e.abs().max())))


@pytest.mark.parametrize("equality", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", SIZES)
def test_entropy_diag_kernel_matches_eager(d, dtype, equality, monkeypatch):
    gen = torch.Generator().manual_seed(d)
    lam = (torch.randn(ROWS, d, generator=gen, dtype=torch.float64) * 2).to(dtype)
    g = torch.randn(ROWS, d, generator=gen, dtype=torch.float64).to(dtype)
    bound = 0.5 * d * PF.LOG_2PI_E + torch.randn(ROWS, generator=gen, dtype=torch.float64) * d
    fn = lambda x: PF.entropy_projection_diag(x, bound.to(dtype), equality)  # noqa: E731
    kernel, eager = _both_paths(fn, lam, g, monkeypatch)
    _assert_close(kernel, eager, dtype)


@pytest.mark.parametrize("n", [3, 20, 40])
def test_kernel_paths_pass_gradcheck(n):
    gen = torch.Generator().manual_seed(n)
    z = torch.randn(9, n, generator=gen, dtype=torch.float64) * 3
    beta = torch.rand(9, generator=gen, dtype=torch.float64) * math.log(n)
    assert torch.autograd.gradcheck(
        lambda x: PF.softmax_entropy_projection(x, beta), (z.requires_grad_(),)
    )
    lam = torch.randn(9, n, generator=gen, dtype=torch.float64)
    bound = 0.5 * n * PF.LOG_2PI_E + torch.randn(9, generator=gen, dtype=torch.float64) * n
    assert torch.autograd.gradcheck(
        lambda x: PF.entropy_projection_diag(x, bound), (lam.requires_grad_(),)
    )
    # the C++ node's double backward (its own formula through the saved std)
    assert torch.autograd.gradgradcheck(lambda x: PF.entropy_projection_diag(x, bound), (lam,))


def _kl_inputs(d, dtype, seed, rows=ROWS):
    gen = torch.Generator().manual_seed(seed)
    mean = torch.randn(rows, d, generator=gen, dtype=torch.float64) * 0.5
    lam = torch.randn(rows, d, generator=gen, dtype=torch.float64) * 0.5
    q_mean = torch.randn(rows, d, generator=gen, dtype=torch.float64) * 0.1
    q_std = (torch.randn(rows, d, generator=gen, dtype=torch.float64) * 0.3).exp()
    g = [torch.randn(rows, d, generator=gen, dtype=torch.float64).to(dtype) for _ in range(2)]
    return [t.to(dtype) for t in (mean, lam, q_mean, q_std)], g


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("rule", ["entropy_kl", "kl"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [*SIZES, 255, 257])  # float32's forward: tiles below 256
def test_kl_diag_kernel_matches_eager(d, dtype, rule, exact, monkeypatch):
    # exact=True: the kernel's closed form, refined on the rows where it lands inside
    (mean, lam, q_mean, q_std), (g_mean, g_std) = _kl_inputs(d, dtype, seed=d)
    # per-row eps: rows with the KL inactive, with the mean moved, and with the mean kept
    eps = torch.linspace(0.02, 0.4, ROWS, dtype=dtype) * d

    def fn(m, lm):
        if rule == "kl":
            return PF.kl_projection(m, lm, q_mean, q_std, eps, exact=exact)
        return PF.entropy_kl_projection(m, lm, q_mean, q_std, eps, 0.5 * eps, exact=exact)

    def run():
        m, lm = mean.clone().requires_grad_(), lam.clone().requires_grad_()
        out = fn(m, lm)
        grads = torch.autograd.grad(out, (m, lm), (g_mean, g_std))
        return [o.detach() for o in out], grads

    (out_k, grad_k) = run()
    with monkeypatch.context() as mp:
        mp.setattr(_kernels, "_ENABLED", False)
        (out_e, grad_e) = run()
    for k, e in zip([*out_k, *grad_k], [*out_e, *grad_e], strict=True):
        assert torch.isfinite(k).all()
        if dtype == torch.float64:
            torch.testing.assert_close(
                k, e, rtol=1e-10, atol=1e-10 * max(1.0, float(e.abs().max()))
            )
        else:
            torch.testing.assert_close(k, e, rtol=1e-4, atol=1e-4 * max(1.0, float(e.abs().max())))


@pytest.mark.parametrize("d", [1, 5, 40])
def test_kl_diag_kernel_passes_gradcheck_and_gradgradcheck(d):
    (mean, lam, q_mean, q_std), _ = _kl_inputs(d, torch.float64, seed=100 + d, rows=11)
    eps = torch.linspace(0.02, 0.4, 11, dtype=torch.float64) * d

    def fn(m, lm):
        return PF.entropy_kl_projection(m, lm, q_mean, q_std, eps, 0.5 * eps)

    inputs = (mean.requires_grad_(), lam.requires_grad_())
    assert torch.autograd.gradcheck(fn, inputs)
    assert torch.autograd.gradgradcheck(fn, inputs)  # second order: the reference graph
    # gradients for one input only (the other a constant)
    assert torch.autograd.gradgradcheck(lambda lm: fn(mean.detach(), lm), (lam,))


def _root_inputs(k, d, dtype, scale, seed):
    """log lambda [k, d] (2x the log-std gaps; the first two rows at +-2 scale), c(1) = r + e as
    the eager path computes it, targets spread over (0, c1), near 0 and near c1, and lower ends
    eta_lo of the bracket (some 0)."""
    gen = torch.Generator().manual_seed(seed)
    log_lam = (torch.randn(k, d, generator=gen, dtype=torch.float64) * scale).to(dtype)
    log_lam[0] = 2 * scale  # extreme rows: every log-std at +-scale
    log_lam[1] = -2 * scale
    zeros = torch.zeros_like(log_lam)
    _, r, e = kl_parts_log_std(zeros, 0.5 * log_lam, zeros, zeros)
    c1 = r + e
    frac = torch.rand(k, generator=gen, dtype=torch.float64)
    third = k // 3
    frac[third : 2 * third] *= 1e-6  # near 0
    frac[2 * third :] = 1 - 1e-6 * frac[2 * third :]  # near c1
    target = c1 * frac.to(dtype)
    eta_lo = (torch.rand(k, generator=gen, dtype=torch.float64) * 0.05).to(dtype)
    eta_lo[::5] = 0.0
    return log_lam.contiguous(), c1, target, eta_lo


@pytest.mark.parametrize("scale", [0.3, 3.0, 20.0])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [1, 2, 3, 7, 8, 9, 16, 17, 33, 64, 100])
def test_kl_diag_exact_root_kernel_matches_cov_root(d, dtype, scale):
    # the fused root of exact=True (csrc/kl_diag_exact.cpp) against exact._cov_root and
    # exact._cov_correction, and its correction terms against exact._corrected_log_std
    from projection_layers import exact

    kernels = _kernels.kernels_for(torch.zeros(1, dtype=dtype))
    log_lam, c1, target, eta_lo = _root_inputs(ROWS, d, dtype, scale, seed=d)
    inside = torch.ones(ROWS, dtype=torch.bool)
    log_eta, log_gamma = exact._cov_root(log_lam, c1, target, eta_lo, inside)
    dlog, dc = exact._cov_correction(log_eta, log_gamma, log_lam, inside)
    z = exact._corrected_log_std(
        0.5 * log_lam, torch.zeros_like(log_lam), target, log_eta, log_gamma, dlog, dc, inside
    )
    steps = exact._steps("gaussian", dtype)
    plain = kernels.kl_diag_exact_root(log_lam, c1, target, eta_lo, steps, False)
    fused = kernels.kl_diag_exact_root(log_lam, c1, target, eta_lo, steps, True)
    assert len(plain) == 4 and len(fused) == 8
    # the root near c1 (1 - eta ~ 1e-6) with lambdas up to e^+-40 resolves 1 - eta from
    # c1 - t, whose rounding it amplifies: the eager solver's digits to ~1e-9 there
    rtol = (1e-10 if scale < 10 else 1e-8) if dtype == torch.float64 else 1e-4
    for k, e in zip([*plain, *fused[:4], fused[4]], [log_eta, log_gamma, dlog, dc] * 2 + [z]):
        assert torch.equal(torch.isfinite(k), torch.isfinite(e))
        torch.testing.assert_close(k, e, rtol=rtol, atol=rtol, equal_nan=True)
    assert torch.isfinite(fused[4]).all()
    # the remaining correction terms: a = eta lambda, s = a + 1 - eta, dδ/d(t - c*) = 1/dc
    a = torch.exp(log_eta.unsqueeze(-1) + log_lam)
    torch.testing.assert_close(fused[5], a, rtol=rtol, atol=0)
    torch.testing.assert_close(fused[6], a + log_gamma.exp().unsqueeze(-1), rtol=rtol, atol=0)
    kept = fused[7] != 0
    torch.testing.assert_close(fused[7][kept], 1 / dc[kept], rtol=rtol, atol=0)


def test_kl_diag_exact_root_kernel_checks_its_arguments():
    from projection_layers import exact

    kernels = _kernels.kernels_for(torch.zeros(1))
    log_lam, c1, target, eta_lo = _root_inputs(5, 3, torch.float32, 1.0, seed=0)
    with pytest.raises(RuntimeError, match="c1"):
        kernels.kl_diag_exact_root(log_lam, c1[:4], target, eta_lo, 4, False)
    with pytest.raises(RuntimeError, match="target"):
        kernels.kl_diag_exact_root(log_lam, c1, target.double(), eta_lo, 4, False)
    assert exact._steps("gaussian", torch.float32) == 4


@pytest.mark.parametrize("rule", ["entropy_kl", "kl"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [1, 6, 17, 100])
def test_exact_kl_diag_kernel_path_matches_eager_on_extreme_inputs(d, dtype, rule, monkeypatch):
    # log-stds of +-20 (float64) / +-8 (float32) around q's: the refined rows in the kernel path
    # (fused root and one-node correction) against dampen_exact_diag, values and gradients
    (mean, lam, q_mean, q_std), (g_mean, g_std) = _kl_inputs(d, dtype, seed=7 * d, rows=64)
    spread = 20.0 if dtype == torch.float64 else 8.0
    lam = (lam.double() * 2 * spread).clamp(-spread, spread).to(dtype)
    eps = torch.logspace(-3, 1, 64, dtype=dtype) * d

    def run():
        m, lm = mean.clone().requires_grad_(), lam.clone().requires_grad_()
        if rule == "kl":
            out = PF.kl_projection(m, lm, q_mean, q_std, eps, exact=True)
        else:
            out = PF.entropy_kl_projection(m, lm, q_mean, q_std, eps, 0.5 * eps, exact=True)
        return [o.detach() for o in out], torch.autograd.grad(out, (m, lm), (g_mean, g_std))

    out_k, grad_k = run()
    with monkeypatch.context() as mp:
        mp.setattr(_kernels, "_ENABLED", False)
        out_e, grad_e = run()
    for k, e in zip([*out_k, *grad_k], [*out_e, *grad_e], strict=True):
        assert torch.isfinite(k).all()
        rtol = 1e-10 if dtype == torch.float64 else 1e-4
        torch.testing.assert_close(k, e, rtol=rtol, atol=rtol * max(1.0, float(e.abs().max())))


@pytest.mark.parametrize("d", [1, 5, 40])
def test_exact_kl_diag_kernel_path_gradients(d, monkeypatch):
    # first derivatives: gradcheck; second: the same (approximate) ones as the eager path
    (mean, lam, q_mean, q_std), _ = _kl_inputs(d, torch.float64, seed=200 + d, rows=11)
    eps = torch.linspace(0.02, 0.4, 11, dtype=torch.float64) * d

    def fn(m, lm):
        return PF.entropy_kl_projection(m, lm, q_mean, q_std, eps, 0.5 * eps, exact=True)

    inputs = (mean.clone().requires_grad_(), lam.clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, inputs)
    assert torch.autograd.gradcheck(lambda lm: fn(mean, lm)[1], (inputs[1],))

    def hvp():
        m, lm = mean.clone().requires_grad_(), lam.clone().requires_grad_()
        out = fn(m, lm)
        loss = (out[0] * torch.cos(out[0])).sum() + (out[1] ** 2).sum()
        g = torch.autograd.grad(loss, (m, lm), create_graph=True)
        return torch.autograd.grad(sum(x.sin().sum() for x in g), (m, lm))

    kernel = hvp()
    with monkeypatch.context() as mp:
        mp.setattr(_kernels, "_ENABLED", False)
        eager = hvp()
    for k, e in zip(kernel, eager, strict=True):
        torch.testing.assert_close(k, e, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [1, 2, 6, 17, 64, 100])
def test_softmax_min_entropy_matches_eager(n, dtype, monkeypatch):
    gen = torch.Generator().manual_seed(n)
    for rows, scale in [(1, 1.0), (ROWS, 3.0), (ROWS, 1e4)]:
        z = (torch.randn(rows, n, generator=gen, dtype=torch.float64) * scale).to(dtype)
        expected = float(PF.softmax_entropy(z.double()).min())
        got = PF.softmax_min_entropy(z)
        with monkeypatch.context() as m:
            m.setattr(_kernels, "_ENABLED", False)
            eager = PF.softmax_min_entropy(z)
        tol = 1e-12 if dtype == torch.float64 else 1e-5
        assert (
            abs(got - expected) <= tol * max(1.0, math.log(n)) and abs(eager - expected) <= tol * 4
        )
    assert PF.softmax_min_entropy(torch.zeros(0, 3)) == math.inf


def test_no_grad_calls_give_the_same_values():
    # without a graph to record the layers call the kernels directly, skipping the autograd node
    gen = torch.Generator().manual_seed(3)
    z = torch.randn(ROWS, 6, generator=gen) * 3
    lam = torch.randn(ROWS, 6, generator=gen)
    with torch.no_grad():
        free = [PF.softmax_entropy_projection(z, 1.0), PF.entropy_projection_diag(lam, 5.0)]
    tracked = [
        PF.softmax_entropy_projection(z.clone().requires_grad_(), 1.0),
        PF.entropy_projection_diag(lam.clone().requires_grad_(), 5.0),
    ]
    for a, b in zip(free, tracked, strict=True):
        assert b.requires_grad and not a.requires_grad
        assert torch.equal(a, b.detach())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kernels_on", [True, False])
def test_softmax_projected_logits_passes_feasible_rows_and_projects_the_rest(
    dtype, kernels_on, monkeypatch
):
    monkeypatch.setattr(_kernels, "_ENABLED", kernels_on)
    gen = torch.Generator().manual_seed(5)
    z = (torch.randn(ROWS, 6, generator=gen, dtype=torch.float64) * 3).to(dtype)
    low, high = PF.softmax_min_entropy(z), float(PF.softmax_entropy(z).max())
    with torch.no_grad():
        assert PF.softmax_projected_logits(z, low - 1e-3) is z  # the bound holds in every row
        got = PF.softmax_projected_logits(z, 0.5 * (low + high))
    want = PF.softmax_entropy_projection(z, 0.5 * (low + high))
    assert torch.equal(got, want)
    # with a graph: the same values and gradients as the layer
    g = torch.randn(z.shape, generator=gen, dtype=dtype)
    for beta in (low - 1e-3, 0.5 * (low + high)):
        x1, x2 = z.clone().requires_grad_(), z.clone().requires_grad_()
        y1, y2 = PF.softmax_projected_logits(x1, beta), PF.softmax_entropy_projection(x2, beta)
        (g1,) = torch.autograd.grad(torch.log_softmax(y1, -1), x1, g)
        (g2,) = torch.autograd.grad(y2, x2, g)
        torch.testing.assert_close(torch.log_softmax(y1, -1), y2)
        torch.testing.assert_close(g1, g2)


def test_softmax_projected_logits_checks_its_bound():
    with pytest.raises(ValueError, match=r"min_entropy must be <= log\(n\)"):
        PF.softmax_projected_logits(torch.zeros(1, 3), 1.2)
    with pytest.raises(TypeError, match="min_entropy must be a float"):
        PF.softmax_projected_logits(torch.zeros(1, 3), torch.tensor([0.5]))
    nan = torch.tensor([[0.0, float("nan")], [0.0, 0.0]])
    with torch.no_grad():  # a NaN row is not "feasible": the projection runs and shows the NaN
        assert torch.isnan(PF.softmax_projected_logits(nan, 0.1)).any()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_kernels_exp_and_expm1_are_within_1_and_2_ulp(dtype):
    # exp_expm1 (csrc/vmath.h) replaces Sleef's expm1 in the KL kernels: its polynomial below
    # ln(2)/2, exp - 1 above; checked on both sides of the switch, tiny arguments and extremes
    gen = torch.Generator().manual_seed(0)
    t = torch.cat(
        [
            torch.linspace(-1, 1, 200_001, dtype=torch.float64),
            torch.randn(100_000, generator=gen, dtype=torch.float64) * 30,
            torch.logspace(-30, 0, 1000, dtype=torch.float64),
            -torch.logspace(-30, 0, 1000, dtype=torch.float64),
        ]
    ).to(dtype)
    e, x = _kernels._load().exp_expm1(t)
    ref = torch.expm1(t.double())  # for float64 torch's own (within 1 ulp)
    finite = torch.isfinite(ref.to(dtype)) & (ref != 0)
    ulps = (x.double() - ref).abs() / (ref.abs() * torch.finfo(dtype).eps)
    assert float(ulps[finite].max()) <= 2.0  # printed 1.74 (float32), 1.98 (float64)
    special = torch.tensor([0.0, math.inf, -math.inf, math.nan, -200.0, 40.0], dtype=dtype)
    torch.testing.assert_close(
        _kernels._load().exp_expm1(special)[1], torch.expm1(special), equal_nan=True
    )
    # the exp (fast_exp) over the whole range, denormal results included
    fi = torch.finfo(dtype)
    top = math.log(fi.max)
    t = torch.linspace(math.log(fi.tiny) - 15, top, 400_001, dtype=torch.float64).to(dtype)
    e, _ = _kernels._load().exp_expm1(t)
    ref = torch.exp(t.double())
    normal = (ref >= fi.tiny) & torch.isfinite(ref.to(dtype))
    assert float(((e.double() - ref).abs() / (ref * fi.eps))[normal].max()) <= 1.0
    # below the normal range: within one unit of the smallest denormal
    assert float((e.double() - ref).abs()[ref < fi.tiny].max()) <= fi.tiny * fi.eps
    torch.testing.assert_close(
        _kernels._load().exp_expm1(special)[0], torch.exp(special), equal_nan=True
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_kernels_log_is_within_1_ulp(dtype):
    # fast_log (csrc/vmath.h) replaces Sleef's log in the soft-max and KL kernels with AVX-512:
    # checked around 1 (both sides of the sqrt(2) switch), over the whole normal and denormal
    # range, and at the special values
    fi = torch.finfo(dtype)
    x = torch.cat(
        [
            torch.linspace(0.5, 2, 400_001, dtype=torch.float64),
            torch.logspace(
                math.log10(fi.tiny) - 5, math.log10(fi.max) - 0.01, 200_000, dtype=torch.float64
            ),
        ]
    ).to(dtype)
    x = x[x > 0]
    ref = torch.log(x.double())  # for float64 torch's own (correctly rounded here)
    ulps = (_kernels._load().fast_log(x).double() - ref).abs() / (ref.abs() * fi.eps)
    assert float(ulps[ref != 0].max()) <= 1.0  # printed 0.65 (float32), 0.99999 (float64)
    special = torch.tensor([0.0, -0.0, -1.0, math.inf, -math.inf, math.nan, 1.0], dtype=dtype)
    torch.testing.assert_close(_kernels._load().fast_log(special), special.log(), equal_nan=True)


# a tile of one column; natural tiles; row mode for float64 and backwards; row mode everywhere
@pytest.mark.parametrize("d", [1, 3, 70, 300])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
@pytest.mark.parametrize("kernels_on", [True, False])
def test_a_bad_q_std_is_named_on_every_path(d, bad, kernels_on, monkeypatch):
    # the fused KL kernels check q's std as they read it (no separate pass); the error must be
    # the eager path's, wherever the bad entry lies (a full tile, the partial last tile, a tail)
    monkeypatch.setattr(_kernels, "_ENABLED", kernels_on)
    rows = 37
    gen = torch.Generator().manual_seed(5)
    for dtype in (torch.float32, torch.float64):
        for where in (0, rows * d - 1, 17 * d + d // 2):
            mean = torch.randn(rows, d, generator=gen, dtype=dtype)
            lam = torch.randn(rows, d, generator=gen, dtype=dtype)
            q_mean = torch.zeros(rows, d, dtype=dtype)
            q_std = torch.ones(rows, d, dtype=dtype)
            q_std.view(-1)[where] = bad
            for grad in (False, True):
                m, lm = mean.clone().requires_grad_(grad), lam.clone().requires_grad_(grad)
                with pytest.raises(ValueError, match=r"q_scale_tril \(q's std\).*positive"):
                    PF.entropy_kl_projection(m, lm, q_mean, q_std, 0.1, 0.05)
                with pytest.raises(ValueError, match=r"q_scale_tril \(q's std\).*positive"):
                    PF.kl_projection(m, lm, q_mean, q_std, 0.1, exact=True)
    set_validate_args(False)  # value checks off: no error (the result is the user's problem)
    try:
        PF.entropy_kl_projection(mean, lam, q_mean, q_std, 0.1, 0.05)
    finally:
        set_validate_args(True)


@pytest.mark.parametrize("use", ["mean", "std"])
def test_kl_diag_node_with_one_output_used_matches_eager(use, monkeypatch):
    # the C++ node gets no gradient for the unused output (it is not materialised as zeros)
    (mean, lam, q_mean, q_std), _ = _kl_inputs(6, torch.float64, seed=7, rows=40)
    grads = []
    for on in (True, False):
        monkeypatch.setattr(_kernels, "_ENABLED", on)
        m, lm = mean.clone().requires_grad_(), lam.clone().requires_grad_()
        new_mean, new_std = PF.entropy_kl_projection(m, lm, q_mean, q_std, 0.1, 0.05)
        out = new_mean if use == "mean" else new_std
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        grads.append((m.grad, lm.grad))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)
