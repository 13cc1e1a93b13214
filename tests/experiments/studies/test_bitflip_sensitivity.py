import pytest

from experiments.runner import run_experiment
from experiments.studies import bitflip_sensitivity as sens


@pytest.mark.slow
def test_smoke_end_to_end_and_report(tmp_path):
    results = run_experiment("configs/bitflip_sensitivity_smoke.yaml", workers=1, out=tmp_path)
    assert len(results) == 2 * 2 * 2  # bits x variants x seeds
    assert {r["bits"] for r in results.values()} == {2, 3}
    for rid, res in results.items():
        assert rid.startswith(f"bits={res['bits']},algo=")
        assert res["optimal_return"] > 0
    table = (tmp_path / "bitflip_sensitivity.md").read_text()
    assert "### 2 bits, 4 steps" in table and "### 3 bits, 6 steps" in table
    assert "PPO-Inq (tempered)" in table and "P(X > Y)" in table
    assert (tmp_path / "bitflip_sensitivity.png").stat().st_size > 0


def test_cells_use_horizons_of_whole_cycles():
    cfg = sens.Config(bits=[4, 6], cycles=5, seeds=[0])
    assert [sens.fig2_config(cfg, n).max_steps for n in cfg.bits] == [40, 60]
    ids = [r.id for r in sens.runs(cfg)]
    assert len(ids) == len(set(ids)) == 2 * (3 + 2)
    with pytest.raises(ValueError, match="bits"):
        sens.Config(bits=[1])
    with pytest.raises(ValueError, match="cycles"):
        sens.Config(cycles=0)
