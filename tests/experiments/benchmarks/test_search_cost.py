"""The search-cost benchmark at tiny settings: its table, its records and the one-eval timing."""

import json

import pytest

from experiments.benchmarks import search_cost

pytest.importorskip("cma")


def test_one_evaluation_is_positive_and_cheaper_than_an_update() -> None:
    t = search_cost.one_evaluation(3, repeats=3, seed=0)
    sec, _ = search_cost.one_run("ProjectionPS", 3, iterations=2, seed=0)
    assert 0 < t < sec  # an update runs 100 such passes


def test_main_prints_and_writes_the_table(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--dims", "2", "3", "--iterations", "2", "--repeats", "1", "--eval-repeats", "2"]
    argv += ["--skip-projection-ps-above", "2", "--out", str(tmp_path)]
    search_cost.main(argv)
    out = capsys.readouterr().out
    assert "| d | K | ProjectionPS | MORE | CMA-ES | one L∘g eval |" in out
    assert "ProjectionPS: skipped" in out  # d = 3 > 2
    record = json.loads((tmp_path / "search_cost.json").read_text())
    assert set(record["summary"]["2"]) == {"ProjectionPS", "MORE", "CMA-ES", "one L∘g eval"}
    assert "ProjectionPS" not in record["summary"]["3"]
    assert record["summary"]["3"]["MORE"]["x_more"] == 1.0
    assert "one L∘g eval" in (tmp_path / "search_cost.md").read_text(encoding="utf-8")
