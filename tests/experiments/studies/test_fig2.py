import json
import math

import pytest

from experiments.runner import run_experiment
from experiments.runner.config import load_yaml
from experiments.studies import fig2


@pytest.mark.slow
def test_fig2_smoke_end_to_end(tmp_path):
    results = run_experiment("configs/fig2_smoke.yaml", workers=1, out=tmp_path)
    # the baselines once, each -Inq variant once per projection
    assert sorted(r["algo"] for r in results.values()) == sorted(
        ["TRPO", "PPO", "PPO-BonusEnt"] + 3 * ["TRPO-Inq", "PPO-Inq"]
    )
    projections = {r["projection"] for r in results.values() if r["algo"].endswith("-Inq")}
    assert projections == set(fig2.PROJECTIONS)
    for res in results.values():
        assert len(res["return"]) == 2  # 256 steps / (2 envs x 64 steps)
        assert res["optimal_return"] == 12.0  # 3 bits, 12 steps: two right-to-left cycles of 6
        assert not math.isnan(res["final_return"])
        if res["algo"].endswith("-Inq"):
            assert res["min_entropy"][0] == pytest.approx(0.99 * math.log(3))
            assert res["min_entropy"][-1] == 0.0
            assert all(e >= b - 1e-5 for e, b in zip(res["entropy"], res["min_entropy"]))
            weight = "inverse_temperature" if res["projection"] == "tempered" else "mixture_weight"
            assert weight in res and len(res["logit_spread"]) == 2
        else:
            assert all(math.isnan(b) for b in res["min_entropy"])
            assert res["projection"] is None
    assert (tmp_path / "fig2.png").stat().st_size > 0
    table = (tmp_path / "fig2.md").read_text()
    for label in ["TRPO", "PPO", "PPO-BonusEnt", "PPO-Inq (tempered)", "TRPO-Inq (mixture)"]:
        assert f"| {label} " in table
    assert "P(X > Y)" in table and (tmp_path / "fig2_claims.png").stat().st_size > 0
    stored = json.loads(
        (tmp_path / "runs" / "algo=PPO-Inq,projection=tempered,seed=0.json").read_text()
    )
    assert stored["params"]["entropy"] == [None, None, None]
    assert list((tmp_path / "tb" / "algo=TRPO-Inq,projection=mixture,seed=0").iterdir())


def test_configs_validate_and_runs_are_distinct():
    for path in ("configs/fig2.yaml", "configs/fig2_smoke.yaml"):
        raw = load_yaml(path)
        assert raw.pop("experiment") == "fig2"
        cfg = fig2.Config(**raw)
        ids = [r.id for r in fig2.runs(cfg)]
        inq = sum(a.endswith("-Inq") for a in cfg.algos)
        per_seed = len(cfg.algos) - inq + inq * len(cfg.projections)
        assert len(ids) == len(set(ids)) == per_seed * len(cfg.seeds)
    raw = load_yaml("configs/fig2.yaml")
    raw.pop("experiment")
    full = fig2.Config(**raw)
    assert len(full.seeds) == 11 and full.algos == list(fig2.ALGOS)
    bonus = fig2.algo_kwargs(full, "PPO-BonusEnt")
    assert bonus["ent_coef"] == full.bonus_ent_coef > 0
    assert "ent_coef" not in fig2.algo_kwargs(full, "PPO")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"algos": ["SAC"]},
        {"seeds": []},
        {"n_bits": 0},
        {"entropy_end": 2.0},
        {"projections": ["softer"]},
        {"entropy_end_iteration": 0},
    ],
)
def test_bad_config(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        fig2.Config(**kwargs)


def test_report_with_partial_results(tmp_path, capsys):
    cfg = fig2.Config(
        seeds=[0, 1, 2], algos=["PPO", "PPO-Inq"], n_bits=3, max_steps=6, bootstrap_reps=200
    )
    nan = float("nan")

    def res(algo, seed, returns):
        inq = algo.endswith("-Inq")
        return {
            "algo": algo,
            "projection": "mixture" if inq else None,
            "seed": seed,
            "return": returns,
            "entropy": [1.0, 0.9],
            "entropy_unprojected": [1.0, 0.8],
            "min_entropy": [1.0, 0.5] if inq else [nan, nan],
            "final_return": returns[-1],
            "steps_per_s": 100.0,
        }

    results = {
        "algo=PPO,seed=0": res("PPO", 0, [1.0, 3.0]),
        "algo=PPO,seed=1": res("PPO", 1, [2.0, 5.0]),
        "algo=PPO,seed=2": res("PPO", 2, [2.0, 4.0]),
        "algo=PPO-Inq,projection=mixture,seed=0": res("PPO-Inq", 0, [0.0, 6.0]),
        "algo=PPO-Inq,projection=mixture,seed=1": res("PPO-Inq", 1, [0.0, 7.0]),
    }
    fig2.report(cfg, results, tmp_path)
    out = capsys.readouterr().out
    first_table = out.split("Does the entropy bound help?")[0]
    rows = {
        cells[0]: cells[1:]
        for line in first_table.splitlines()
        if line.startswith("| ") and not line.startswith("| variant")
        for cells in [[c.strip() for c in line.strip("|").split("|")]]
    }
    # three PPO seeds: IQM of (3, 4, 5) is 4; two PPO-Inq seeds, both above every PPO seed
    assert rows["PPO"][0] == "3" and rows["PPO"][2:4] == ["4.0", "3.0 / 5.0"]
    point, low, high = (
        float(x) for x in rows["PPO"][1].replace("[", "").replace(",", "").replace("]", "").split()
    )
    assert point == 4.0 and 3.0 <= low <= point <= high <= 5.0
    assert rows["PPO-Inq (mixture)"][0] == "2"
    claim = [line for line in out.splitlines() if line.startswith("| PPO-Inq (mixture) | PPO ")]
    cells = [c.strip() for c in claim[0].strip("|").split("|")]
    # both runs above every PPO run, which two runs cannot make a verdict of
    assert cells[2:] == ["2", "1.00 [1.00, 1.00]", "too few runs (2 < 3)"]
    assert (tmp_path / "fig2.png").exists() and (tmp_path / "fig2_claims.png").exists()


def test_ppo_proj_is_judged_against_ppo_and_ppo_inq_and_reports_its_drift():
    cfg = fig2.Config(algos=["PPO", "PPO-Inq", "PPO-Proj"], projections=["tempered"], seeds=[0])
    ids = [r.id for r in fig2.runs(cfg)]
    assert "algo=PPO-Proj,projection=tempered,seed=0" in ids
    by_variant = {
        label: [{"final_return": 10.0 + i, "kl_next_max": [math.nan, 0.03 * (1 + i)]}]
        for i, label in enumerate(["PPO", "PPO-Inq (tempered)", "PPO-Proj (tempered)"])
    }
    pairs = {(c.x, c.y) for c in fig2.claims(cfg, by_variant)}
    assert pairs == {
        ("PPO-Inq (tempered)", "PPO"),
        ("PPO-Proj (tempered)", "PPO"),
        ("PPO-Proj (tempered)", "PPO-Inq (tempered)"),
    }
    text = fig2._drift_text(cfg, by_variant)
    assert "| PPO-Proj (tempered) |" in text and "| 3.00 " in text
    assert fig2._drift_text(fig2.Config(seeds=[0]), by_variant) == ""  # no PPO-Proj: no table
