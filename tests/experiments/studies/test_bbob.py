"""BBOB study end to end (smoke config) through the runner, and its ECDF area."""

import json
import math

import numpy as np
import pytest

from experiments.runner import run_experiment
from experiments.studies.bbob import TARGETS, Config, ecdf_area, runtimes
from tests import ROOT

pytest.importorskip("cocoex")


@pytest.mark.slow
def test_bbob_smoke_end_to_end(tmp_path):
    out = tmp_path / "bbob"
    results = run_experiment(ROOT / "configs" / "bbob_smoke.yaml", out=out, quiet=True)
    assert len(results) == 4
    for res in results.values():
        assert res["budget"] == 30 * 2 and len(res["problems"]) == 3
        for p in res["problems"]:
            assert len(p["runtimes"]) == len(TARGETS) and p["final"] >= 0
            hit = [r for r in p["runtimes"] if r is not None]
            assert hit == sorted(hit) and all(1 <= r <= res["budget"] for r in hit)
    summary = json.loads((out / "bbob_summary.json").read_text())
    assert set(summary["ecdf_area"]) == {
        f"{a},d=2" for a in ("ProjectionPS", "MORE", "REPS", "CMA-ES")
    }
    for v in summary["ecdf_area"].values():
        assert 0 <= v["ci95"][0] <= v["area"] <= v["ci95"][1] <= 1
    # COCO's logger wrote its files, merged per algorithm for cocopp
    assert list((out / "coco" / "ProjectionPS").rglob("*.info"))
    assert (out / "bbob.png").read_bytes()[:4] == b"\x89PNG"
    again = run_experiment(ROOT / "configs" / "bbob_smoke.yaml", out=out, quiet=True)
    assert again == results


def test_runtimes_and_area():
    values = np.array([200.0, 50.0, 50.0, 1.0 + 1e-7])
    rt = runtimes(values, 1.0)
    assert rt[0] == 2 and rt[-1] is None  # 1e2 at evaluation 2; 1e-8 never
    assert ecdf_area(np.zeros((2, 3)), 100) == 1.0
    assert ecdf_area(np.full((2, 3), math.inf), 100) == 0.0
    assert ecdf_area(np.array([[1.0]]), 100) == pytest.approx(0.5)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="dims"):
        Config(dims=[7])
    with pytest.raises(ValueError, match="functions"):
        Config(functions=[25])
    with pytest.raises(ValueError, match="beta"):
        Config(beta=0.2)


def test_every_searcher_is_built_and_unknown_names_are_refused():
    import torch

    from experiments.studies.searchers import SEARCHERS, make_searcher

    mean, cov = torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    kw = {"eps": 0.1, "beta": 0.05, "more_ridge": 0.1, "sigma0": 1.0, "population": 5, "seed": 0}
    steps = {}
    for name in SEARCHERS:
        searcher = make_searcher(name, mean, cov, **kw)
        steps[name] = getattr(searcher, "step_size", None)
    assert steps["ProjectionPS-CSA"] == steps["CAS-MORE"] == "csa"
    assert steps["ProjectionPS"] == steps["MORE"] == "bound"
    with pytest.raises(ValueError, match="algo must be one of"):
        make_searcher("CMA", mean, cov, **kw)
    assert Config(algos=["ProjectionPS-CSA", "CAS-MORE"]).algos == ["ProjectionPS-CSA", "CAS-MORE"]
