"""Checkpointed training of the SB3 variants: the same training as one ``learn`` call, and a run
cut off half-way continues from its last checkpoint."""

import hashlib
import json

import pytest

from experiments.studies.appendix_b import make_env
from experiments.studies.sb3_variants import make_variant, train_run

PPO_KW = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
TRPO_KW = {"n_steps": 64, "batch_size": 64, "n_critic_updates": 2, "cg_max_steps": 5}
TOTAL = 7 * 128  # seven iterations of both families (TRPO: 64 steps x 2 environments)


def _model(algo):
    kw = PPO_KW if algo.startswith("PPO") else TRPO_KW
    venv = make_env("Pendulum-v1", 1 if algo.startswith("PPO") else 2, 0, normalize=True)
    return make_variant(algo, venv, seed=0, kwargs=kw)


def _digest(model):
    data = b"".join(p.detach().numpy().tobytes() for p in model.policy.parameters())
    return hashlib.sha1(data).hexdigest()


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["PPO-Inq", "TRPO"])
def test_checkpointed_training_is_one_learn_call(algo, tmp_path):
    whole = train_run(_model(algo), TOTAL)
    pieces = train_run(_model(algo), TOTAL, checkpoint_dir=tmp_path, checkpoint_iterations=2)
    assert _digest(pieces.model) == _digest(whole.model)
    assert pieces.history == whole.history and len(whole.history) == 7
    assert pieces.resumed_at == [] and pieces.timesteps_trained == TOTAL
    if algo.endswith("-Inq"):  # the bound still falls over the whole run, not per piece
        bounds = [h["min_entropy"] for h in pieces.history]
        assert bounds[-1] == pytest.approx(pieces.model.entropy_schedule.end)
        assert all(a > b for a, b in zip(bounds, bounds[1:]))


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["PPO-Inq", "PPO"])
def test_interrupted_run_continues_from_its_last_checkpoint(algo, tmp_path, monkeypatch):
    model = _model(algo)
    cls, learn, calls = type(model), type(model).learn, []

    def dying_learn(self, *args, **kwargs):  # the third piece is cut off
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(cls, "learn", dying_learn)
    with pytest.raises(KeyboardInterrupt):
        train_run(model, TOTAL, checkpoint_dir=tmp_path, checkpoint_iterations=2)
    monkeypatch.setattr(cls, "learn", learn)
    meta = json.loads((tmp_path / "checkpoint.json").read_text())
    assert meta["timesteps"] == 4 * 128
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint.json",
        "model_512.zip",
        "vecnormalize_512.pkl",
    ]

    resumed = train_run(_model(algo), TOTAL, checkpoint_dir=tmp_path, checkpoint_iterations=2)
    whole = train_run(_model(algo), TOTAL)
    assert resumed.resumed_at == [512] and resumed.timesteps_trained == TOTAL - 512
    assert resumed.model.num_timesteps == TOTAL
    assert [h["timesteps"] for h in resumed.history] == [128 * (i + 1) for i in range(7)]
    assert resumed.history[:4] == whole.history[:4]  # what was saved is kept as it was
    assert resumed.history[4:] != whole.history[4:]  # new episodes, new seed
    assert [h["min_entropy"] for h in resumed.history] == [h["min_entropy"] for h in whole.history]
    # the normalisation statistics carry on (one extra reset observation), not start again
    vec = resumed.model.get_vec_normalize_env()
    assert vec.obs_rms.count == pytest.approx(whole.model.get_vec_normalize_env().obs_rms.count + 1)


def test_checkpoint_of_a_longer_run_and_bad_arguments_are_refused(tmp_path):
    (tmp_path / "checkpoint.json").write_text(json.dumps({"timesteps": 10_000}))
    with pytest.raises(ValueError, match="beyond total_timesteps=256"):
        train_run(_model("PPO"), 256, checkpoint_dir=tmp_path)
    with pytest.raises(ValueError, match="total_timesteps must be >= 1"):
        train_run(_model("PPO"), 0)
    with pytest.raises(ValueError, match="checkpoint_iterations must be >= 1"):
        train_run(_model("PPO"), 256, checkpoint_dir=tmp_path, checkpoint_iterations=0)
