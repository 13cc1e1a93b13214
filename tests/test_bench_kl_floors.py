"""experiments.bench_kl_floors: the probe nodes compute what they claim (so none of their work is
optimised away), and the benchmark runs end to end at a tiny size."""

import pytest
import torch

from experiments import bench_kl_floors
from experiments.bench_kl_floors import probe_module


def _inputs(rows: int, d: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    mean, lam, q_mean = (torch.randn(rows, d, generator=gen) * 0.5 for _ in range(3))
    q_std = torch.rand(rows, d, generator=gen) + 0.5
    return mean, lam, q_mean, q_std


@pytest.mark.parametrize("rows,d", [(10, 6), (7, 13), (64, 1), (3, 70)])  # with partial blocks
def test_arithmetic_floor_forward_computes_the_layers_per_element_terms(rows, d) -> None:
    mean, lam, q_mean, q_std = _inputs(rows, d)
    new_mean, new_std, big_e, sums = probe_module().arithmetic_forward(mean, lam, q_mean, q_std)
    c = probe_module().constants  # the probe's stand-ins for the per-row values
    m, lm, qm, qs = (t.double() for t in (mean, lam, q_mean, q_std))
    rho = lm - qs.log() + c["s"]
    mix = c["eta"] * torch.exp(2 * rho) + (1 - c["eta"])
    torch.testing.assert_close(big_e.double(), torch.exp(2 * rho), rtol=1e-6, atol=0)
    torch.testing.assert_close(new_std.double(), qs * mix.sqrt(), rtol=1e-6, atol=0)
    torch.testing.assert_close(new_mean.double(), qm + c["eta1"] * (m - qm), rtol=1e-6, atol=1e-7)
    totals = sums.double().sum(-1)
    expected = torch.stack(
        [(((m - qm) / qs) ** 2).sum(), torch.expm1(2 * rho).sum(), mix.log().sum()]
    )
    torch.testing.assert_close(totals, expected, rtol=1e-5, atol=1e-5)


def test_arithmetic_floor_backward_computes_its_products() -> None:
    mean, lam, q_mean, q_std = _inputs(9, 7, seed=1)
    _, new_std, big_e, _ = probe_module().arithmetic_forward(mean, lam, q_mean, q_std)
    g_mean, g_std = _inputs(9, 7, seed=2)[:2]
    c = probe_module().constants
    grad_mean, grad_lam = probe_module().arithmetic_backward(
        g_mean, g_std, mean, q_mean, q_std, new_std, big_e
    )
    qs, ns, e = q_std.double(), new_std.double(), big_e.double()
    p = c["eta"] * e * (qs / ns) ** 2
    z = g_std.double() * ns + c["t1_bar"]
    torch.testing.assert_close(
        grad_lam.double(), p * z + c["r_bar"] * e - c["lam_shift"], rtol=1e-5, atol=1e-6
    )
    delta = (mean - q_mean).double()
    expected_mean = c["eta1"] * g_mean.double() + c["m_bar"] * delta / qs**2
    torch.testing.assert_close(grad_mean.double(), expected_mean, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["interface_floor", "arithmetic_floor"])
def test_floor_nodes_are_autograd_nodes_with_the_layers_interface(name) -> None:
    mean, lam, q_mean, q_std = _inputs(5, 3)
    mean.requires_grad_()
    lam.requires_grad_()
    new_mean, new_std, _ = getattr(probe_module(), name)(mean, lam, q_mean, q_std)
    assert new_mean.shape == new_std.shape == (5, 3)
    (new_mean.sum() + new_std.sum()).backward()
    assert mean.grad.shape == lam.grad.shape == (5, 3)
    if name == "interface_floor":
        assert not new_mean.any() and not new_std.any() and not mean.grad.any()


def test_floor_nodes_refuse_what_they_do_not_handle() -> None:
    mean, lam, q_mean, q_std = _inputs(4, 2)
    with pytest.raises(RuntimeError, match="mean must be a contiguous float32"):
        probe_module().arithmetic_floor(mean.double(), lam, q_mean, q_std)
    with pytest.raises(RuntimeError, match="q_std must have the shape of mean"):
        probe_module().interface_floor(mean, lam, q_mean, q_std[:, :1].contiguous())


def test_the_benchmark_prints_a_ratio_for_every_case(capsys) -> None:
    rows = bench_kl_floors.main(["--batches", "20", "--dims", "1", "5", "--repeats", "1"])
    names = [c.name for c in bench_kl_floors.cases()]
    assert names == ["entropy+KL diag", "interface floor", "traffic floor", "arithmetic floor"]
    assert [(r["layer"], r["d"]) for r in rows] == [(n, d) for d in (1, 5) for n in names]
    assert all(r["proj"] > 0 and r["plain"] > 0 for r in rows)
    out = capsys.readouterr().out
    assert "arithmetic floor" in out and out.count("\n") >= 4
