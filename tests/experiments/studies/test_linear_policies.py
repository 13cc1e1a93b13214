"""Linear-policy study end to end (smoke config) through the runner."""

import json

import numpy as np
import pytest

from experiments.runner import run_experiment
from experiments.studies.linear_policies import Config, RunningStats, episodes_to_reach, runs
from tests import ROOT

pytest.importorskip("mujoco")


@pytest.mark.slow
def test_linear_policies_smoke_end_to_end(tmp_path):
    out = tmp_path / "lp"
    results = run_experiment(ROOT / "configs" / "linear_policies_smoke.yaml", out=out, quiet=True)
    assert len(results) == 3
    for res in results.values():
        assert res["d"] == 16 and res["K"] == 12
        assert res["episodes"] == [0, 12, 24] and len(res["train_return"]) == 2
        assert np.isfinite(res["eval_return"]).all()
    summary = json.loads((out / "linear_policies_summary.json").read_text())
    assert set(summary) == {"Swimmer-v5,ProjectionPS", "Swimmer-v5,MORE", "Swimmer-v5,CMA-ES"}
    assert "Mania et al." in (out / "linear_policies.md").read_text()
    again = run_experiment(ROOT / "configs" / "linear_policies_smoke.yaml", out=out, quiet=True)
    assert again == results


def test_running_stats_match_numpy():
    gen = np.random.default_rng(0)
    x = gen.normal(3.0, 2.0, size=(50, 4))
    stats = RunningStats(4)
    for chunk in np.array_split(x, 7):
        stats.update(chunk)
    np.testing.assert_allclose(stats.mean, x.mean(0))
    np.testing.assert_allclose(stats.std, x.std(0))


def test_bad_config_raises():
    with pytest.raises(ValueError, match="algos"):
        Config(algos=["ARS"])
    with pytest.raises(ValueError, match="sigma0"):
        Config(sigma0=0.0)


def test_env_seeds_replace_the_seeds_of_one_env():
    cfg = Config(
        envs=["Swimmer-v5", "Hopper-v5"],
        seeds=[0, 1, 2, 3, 4],
        algos=["CMA-ES"],
        env_seeds={"Hopper-v5": [0, 1, 2]},
    )
    ids = [r.id for r in runs(cfg)]
    assert sum("Swimmer" in i for i in ids) == 5 and sum("Hopper" in i for i in ids) == 3
    with pytest.raises(ValueError, match="env_seeds"):
        Config(envs=["Swimmer-v5"], env_seeds={"Hopper-v5": [0]})
    with pytest.raises(ValueError, match="env_seeds"):
        Config(envs=["Swimmer-v5"], env_seeds={"Swimmer-v5": []})


def test_episodes_to_reach_is_the_first_evaluation_at_the_threshold():
    result = {"episodes": [0, 12, 24, 36], "eval_return": [10.0, 330.0, 300.0, 400.0]}
    assert episodes_to_reach(result, 325.0) == 12
    assert episodes_to_reach(result, 400.0) == 36
    assert episodes_to_reach(result, 401.0) is None
