import pytest

from experiments.runner import run_experiment
from experiments.studies import trust_region_sensitivity as sens


@pytest.mark.slow
def test_smoke_end_to_end_and_report(tmp_path):
    results = run_experiment("configs/trust_region_sensitivity_smoke.yaml", workers=1, out=tmp_path)
    assert len(results) == 2 * 2  # cells x variants
    assert {(r["lr_scale"], r["n_epochs"]) for r in results.values()} == {(1.0, 2), (10.0, 2)}
    for res in results.values():
        assert len(res["kl_next_max"]) == 3 and res["kl_next_max"][1] > 0
    text = (tmp_path / "trust_region_sensitivity.md").read_text()
    assert "lr x10 (0.003), 2 epochs" in text and "P(PPO-Proj > PPO)" in text
    assert "P(base > cell)" in text and "how far the acting policy moved" in text
    assert (tmp_path / "trust_region_sensitivity.png").stat().st_size > 0


def test_cells_scale_the_learning_rate_and_set_the_epochs():
    cfg = sens.Config(cells=[[1, 10], [3, 10], [1, 30]], seeds=[0, 1])
    subs = [sens.sub_config(cfg, c) for c in cfg.cells]
    assert [s.ppo["learning_rate"] for s in subs] == pytest.approx([3e-4, 9e-4, 3e-4])
    assert [s.ppo["n_epochs"] for s in subs] == [10, 10, 30]
    ids = [r.id for r in sens.runs(cfg)]
    assert len(ids) == len(set(ids)) == 3 * 2 * 2
    assert ids[0] == "lr_scale=1.0,n_epochs=10,env=Hopper-v5,algo=PPO,seed=0"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cells": []}, "cells"),
        ({"cells": [[0, 10]]}, "learning-rate scale > 0"),
        ({"cells": [[1, 0]]}, "n_epochs >= 1"),
        ({"cells": [[1, 10], [1.0, 10]]}, "distinct"),
        ({"algos": ["TRPO"]}, "PPO variants"),
    ],
)
def test_bad_configs_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sens.Config(**kwargs)
