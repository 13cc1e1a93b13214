"""experiments.benchmarks.sb3: one row per (case, pair), for gymnasium ids and the new spaces."""

import pytest

from experiments.benchmarks import sb3 as bench_sb3


@pytest.mark.slow
def test_rows_for_ids_and_cases(capsys) -> None:
    rows = bench_sb3.main(
        ["--steps", "32", "--reps", "1", "--envs", "MultiBinary", "BitFlipping-dict", "--inactive"]
    )
    assert [(r["env"], r["pair"]) for r in rows] == [
        ("MultiBinary", "PPO"),
        ("MultiBinary", "TRPO"),
        ("BitFlipping-dict", "PPO"),
        ("BitFlipping-dict", "TRPO"),
    ]
    assert all(r["ratio"] > 0 and r["base_steps_per_s"] > 0 for r in rows)
    assert "| BitFlipping-dict | TRPO |" in capsys.readouterr().out


def test_every_case_builds_its_variants() -> None:
    for name, (make_env, policy, kwargs) in bench_sb3.CASES.items():
        for algo in ("PPO-Inq", "TRPO"):
            model = bench_sb3.make_variant(algo, make_env(), seed=0, kwargs=kwargs, policy=policy)
            assert model.num_timesteps == 0, name


def test_softmax_method_reaches_the_inq_policy(monkeypatch, capsys) -> None:
    seen = []
    real = bench_sb3.make_variant

    def spy(algo, env, **kw):
        model = real(algo, env, **kw)
        if algo.endswith("-Inq"):
            seen.append(model.policy.softmax_method)
        return model

    monkeypatch.setattr(bench_sb3, "make_variant", spy)
    args = ["--steps", "16", "--reps", "1", "--envs", "CartPole-v1", "--pairs", "PPO"]
    bench_sb3.main([*args, "--softmax-method", "mixture"])
    assert seen == ["mixture"]
    assert "soft-max: mixture" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench_sb3.main(["--softmax-method", "nope"])
