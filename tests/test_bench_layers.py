"""experiments.bench_layers end to end at a tiny size: every case yields a timed row."""

import torch

from experiments import bench_layers


def test_every_case_runs_and_prints_a_row(capsys) -> None:
    rows = bench_layers.main(["--batches", "20", "--dims", "1", "3", "--repeats", "1"])
    assert {r["layer"] for r in rows} == {c.name for c in bench_layers.CASES}
    assert len(rows) == 2 * len(bench_layers.CASES)
    for r in rows:
        assert r["proj"] > 0 and r["plain"] > 0 and r["copy"] > 0, r
    out = capsys.readouterr().out
    assert "E+KL diag floor" in out and "proj/plain" in out


def test_the_traffic_floor_reads_and_writes_what_it_says() -> None:
    # the floor's outputs depend on all four inputs, and its gradients flow to mean and lam
    gen = torch.Generator().manual_seed(0)
    mean, lam, q_mean, q_std = bench_layers._gauss_inputs(False, True)(5, 3, gen)
    mean.requires_grad_()
    lam.requires_grad_()
    new_mean, new_std = bench_layers._kl_traffic_floor(mean, lam, q_mean, q_std)
    torch.testing.assert_close(new_mean, q_mean + mean * q_std)
    torch.testing.assert_close(new_std, lam * q_std)
    (new_mean.sum() + new_std.sum()).backward()
    torch.testing.assert_close(mean.grad, q_std)
    torch.testing.assert_close(lam.grad, q_std)
