"""The Appendix B experiment end to end at the smoke budget (configs/appendix_b_smoke.yaml)."""

import json
import math
import re

import pytest

from experiments.runner import load_experiment, run_experiment
from experiments.studies.appendix_b import Config, algo_kwargs, runs
from experiments.studies.sb3_variants import VARIANT_NAMES, variant
from tests import ROOT


def test_full_config_is_the_default_and_has_220_runs():
    exp = load_experiment(ROOT / "configs" / "appendix_b.yaml")
    assert exp.cfg == Config()
    assert len(runs(exp.cfg)) == 4 * 5 * 11
    assert exp.cfg.total_timesteps == 1_000_000


def test_algo_kwargs_families_and_bonus():
    cfg = Config()
    assert algo_kwargs(cfg, "Hopper-v5", "PPO")["ent_coef"] == 0.0
    assert algo_kwargs(cfg, "Hopper-v5", "PPO-BonusEnt")["ent_coef"] == cfg.bonus_ent_coef
    assert "target_kl" not in algo_kwargs(cfg, "Hopper-v5", "TRPO")
    assert algo_kwargs(cfg, "HalfCheetah-v5", "TRPO-Inq")["target_kl"] == 0.04
    assert algo_kwargs(cfg, "Hopper-v5", "TRPO")["n_steps"] * 2 == cfg.ppo["n_steps"]
    with pytest.raises(ValueError, match="algo"):
        algo_kwargs(cfg, "Hopper-v5", "SAC")


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="algos"):
        Config(algos=["PPO", "DQN"])
    with pytest.raises(ValueError, match="entropy_end_std_ratio"):
        Config(entropy_end_std_ratio=0.0)


@pytest.mark.slow
def test_smoke_runs_resumes_and_reports(tmp_path, capsys):
    out = tmp_path / "out"
    config = ROOT / "configs" / "appendix_b_smoke.yaml"
    results = run_experiment(config, out=out, quiet=True)
    assert len(results) == len(VARIANT_NAMES)
    d = 3  # Hopper's action dimension
    for run_id, res in results.items():
        assert res["timesteps"] == [256, 512]
        assert all(math.isfinite(r) for r in res["return"])
        assert math.isfinite(res["final_return"])
        assert res["resumed_at"] == []
        if variant(res["algo"]).bounded:
            start, end = res["min_entropy"]
            assert start == pytest.approx(0.5 * d * math.log(2 * math.pi * math.e))  # H0
            assert end == pytest.approx(start + d * math.log(0.5))  # two iterations: start, end
            assert all(h >= b - 1e-5 for h, b in zip(res["entropy"], res["min_entropy"]))
        else:
            assert all(math.isnan(b) for b in res["min_entropy"])
        if variant(res["algo"]).trust_region:  # the acting policy within the default bound
            assert len(res["trust_region"]["kl_max"]) == 2
            assert all(kl <= 0.03 * (1 + 1e-6) for kl in res["trust_region"]["kl_max"])
        run_dir = out / "tb" / run_id
        assert (run_dir / "model.zip").exists() and (run_dir / "vecnormalize.pkl").exists()
    # the entropy bonus changes PPO's update, the bound (inactive at this budget) does not
    assert (
        results["env=Hopper-v5,algo=PPO-BonusEnt,seed=0"]["entropy"][1]
        > (results["env=Hopper-v5,algo=PPO,seed=0"]["entropy"][1])
    )
    assert list((out / "checkpoints").glob("*")) == []  # none left once the records are saved
    table = (out / "appendix_b.md").read_text()
    for algo in VARIANT_NAMES:
        assert f"| {algo} " in table
    kl_next = results["env=Hopper-v5,algo=PPO-Proj,seed=0"]["trust_region"]["kl_next_max"]
    worst = max(k for k in kl_next if not math.isnan(k))  # none before the second rollout
    assert re.search(rf"\| PPO-Proj: max +\| {worst / 0.03:.2f} ", table)
    bound_end = results["env=Hopper-v5,algo=PPO-Inq,seed=0"]["min_entropy"][-1]
    ppo_end = sum(results["env=Hopper-v5,algo=PPO,seed=0"]["entropy"]) / 2  # both of its iterations
    assert re.search(rf"\| bound at the end \(-Inq\) +\| {bound_end:.2f} ", table)
    assert re.search(rf"\| PPO +\| {ppo_end:.2f} ", table)
    assert (out / "appendix_b.png").stat().st_size > 10_000
    stamp = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    again = run_experiment(config, out=out, quiet=True)  # resumes: nothing is redone
    assert again == json.loads(json.dumps(results))
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")} == stamp
