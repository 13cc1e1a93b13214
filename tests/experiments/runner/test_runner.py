"""Tests of experiments.runner and the CLI: demo end to end, seeds, failures, resume, workers."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.__main__ import main
from experiments.runner import (
    ConfigChangedError,
    ExperimentFailed,
    NoResultsError,
    OutDirBusyError,
    Run,
    RunTask,
    load_experiment,
    make_run_id,
    run_experiment,
)
from experiments.runner.config import ConfigError, dump_yaml
from tests import ROOT

REPO = ROOT
DEMO_SMOKE = REPO / "configs" / "demo_smoke.yaml"

SEEDED = """
    import random
    from dataclasses import dataclass, field
    import numpy as np
    import torch
    from experiments.runner import Run

    @dataclass
    class Config:
        seeds: list[int] = field(default_factory=lambda: [0, 1, 2])

    def runs(cfg):
        return [Run.make(s) for s in cfg.seeds]

    def run(cfg, run, writer):
        # global generators only: the runner seeds them from run.seed
        return {"torch": torch.rand(3).tolist(), "numpy": np.random.rand(2),
                "random": random.random(), "threads": torch.get_num_threads()}

    def report(cfg, results, outdir):
        (outdir / "report.json").write_text(str(sorted(results)))
"""

INDEXED_RUNS = """
    from dataclasses import dataclass
    from pathlib import Path
    from experiments.runner import Run

    @dataclass
    class Config:
        n: int = {n}

    def runs(cfg):
        return [Run.make(i, i=i) for i in range(cfg.n)]
"""
"""Head of a toy experiment with ``n`` runs ``i=0..n-1`` (``n`` filled in by ``format``)."""

FAILING = (
    INDEXED_RUNS.format(n=4)
    + """
    def run(cfg, run, writer):
        if run.seed == 1:
            raise RuntimeError("boom in run one")
        if run.seed == 2:
            return [1, 2]
        if run.seed == 3:
            return {"bad": object()}
        return {"ok": True}

    def report(cfg, results, outdir):
        (outdir / "report.txt").write_text("reported")
"""
)

SLOW = """
    import time
    from dataclasses import dataclass
    from experiments.runner import Run

    @dataclass
    class Config:
        n: int = 6
        sleep: float = 0.5

    def runs(cfg):
        return [Run.make(i, i=i) for i in range(cfg.n)]

    def run(cfg, run, writer):
        time.sleep(cfg.sleep)
        return {"i": run.params["i"]}

    def report(cfg, results, outdir):
        (outdir / "report.txt").write_text(" ".join(str(r["i"]) for r in results.values()))
"""

CHECKPOINTED = (
    INDEXED_RUNS.format(n=2)
    + """
    def run(cfg, run, writer, checkpoint_dir=None):
        # run 1 saves half its work, then dies; called again it finds that and finishes
        ckpt = Path(checkpoint_dir)
        writer.add_scalar("progress", 1.0, 1)
        if run.seed == 1 and not (ckpt / "half.txt").exists():
            ckpt.mkdir(parents=True)
            (ckpt / "half.txt").write_text("half")
            raise RuntimeError("cut off half-way")
        done = (ckpt / "half.txt").read_text() if ckpt.exists() else ""
        return {"i": run.params["i"], "resumed_from": done}

    def report(cfg, results, outdir):
        pass
"""
)


def _write_config(path: Path, data: dict) -> Path:
    path.write_text(dump_yaml(data))
    return path


def _stats(paths):
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in paths}


def test_run_ids_encode_params_and_are_checked():
    assert make_run_id({"algo": "ppo", "eps": 0.1, "dims": [2, 3]}, seed=4) == (
        "algo=ppo,eps=0.1,dims=2+3,seed=4"
    )
    run = Run.make(7, env="Hopper-v5", beta=1e-05, on=True)
    assert run.id == "env=Hopper-v5,beta=1e-05,on=true,seed=7"
    assert run.params == {"env": "Hopper-v5", "beta": 1e-05, "on": True} and run.seed == 7
    assert make_run_id({"name": "a b/c"}) == "name=a_b_c"
    for bad_id in ["", "a/b", ".hidden", "x" * 201]:
        with pytest.raises(ValueError, match="Run id"):
            Run(bad_id, 0)
    for bad_seed in [-1, 2**32, 1.0, True]:
        with pytest.raises(ValueError, match="seed"):
            Run("ok", bad_seed)


def test_load_experiment_errors_name_the_problem(tmp_path):
    cfg = load_experiment(DEMO_SMOKE, ["dim=4", "sigmas=[0.2]"]).cfg
    assert cfg.dim == 4 and cfg.sigmas == [0.2] and cfg.iters == 20
    bad = _write_config(tmp_path / "bad.yaml", {"experiment": "demo", "dimm": 3})
    with pytest.raises(
        ConfigError, match=r"bad.yaml: unknown config key 'dimm'; did you mean 'dim'"
    ):
        load_experiment(bad)
    with pytest.raises(ConfigError, match=r"config key 'iters': expected int, got str 'many'"):
        load_experiment(DEMO_SMOKE, ["iters=many"])
    with pytest.raises(ConfigError, match=r"unknown override key 'sigma'; did you mean 'sigmas'"):
        load_experiment(DEMO_SMOKE, ["sigma=0.1"])
    with pytest.raises(ConfigError, match="needs a key 'experiment'"):
        load_experiment({"dim": 3})
    with pytest.raises(ConfigError, match=r"unknown experiment 'nope_not_a_module'.*demo"):
        load_experiment({"experiment": "nope_not_a_module"})
    with pytest.raises(ConfigError, match="override key 'experiment' is not allowed"):
        load_experiment(DEMO_SMOKE, ["experiment=other"])
    with pytest.raises(ConfigError, match="dim must be >= 1"):
        load_experiment(DEMO_SMOKE, ["dim=0"])


def test_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    results = run_experiment(DEMO_SMOKE, ["iters=15"], out=out)
    ids = [f"sigma={s},seed={k}" for s in (0.1, 0.5) for k in (0, 1)]
    assert list(results) == ids
    for run_id, res in results.items():
        assert len(res["best_f"]) == 16 and res["final_f"] == res["best_f"][-1]
        assert all(a >= b for a, b in zip(res["best_f"], res["best_f"][1:]))  # best so far
        record = json.loads((out / "runs" / f"{run_id}.json").read_text())
        assert record["result"] == res and record["params"] == {"sigma": res["sigma"]}
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "demo.md").read_text()
    assert "| sigma | runs | final f (mean ± std) |" in table and table.count("\n| 0.") == 2
    assert table in capsys.readouterr().out
    resolved = (out / "config.yaml").read_text()
    assert "experiment: demo" in resolved and "iters: 15" in resolved and "cond: 10.0" in resolved
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tb" / ids[0]))
    events.Reload()
    steps = [e.step for e in events.Scalars("best_f")]
    assert steps == list(range(1, 16))
    assert [e.value for e in events.Scalars("best_f")][-1] == pytest.approx(
        results[ids[0]]["final_f"]
    )


def test_same_seed_same_numbers(tmp_path):
    a = run_experiment(DEMO_SMOKE, tensorboard=False, out=tmp_path / "a")
    b = run_experiment(DEMO_SMOKE, tensorboard=False, out=tmp_path / "b")
    assert a == b
    c = run_experiment(DEMO_SMOKE, ["seeds=[7]"], tensorboard=False, out=tmp_path / "c")
    assert c["sigma=0.1,seed=7"]["best_f"] != a["sigma=0.1,seed=0"]["best_f"]


def test_runner_seeds_global_generators_in_process_and_in_workers(tmp_path, write_module):
    name = write_module("seeded_exp", SEEDED)
    config = _write_config(tmp_path / "seeded.yaml", {"experiment": name, "seeds": [0, 1, 2]})
    local = run_experiment(config, out=tmp_path / "local", tensorboard=False)
    assert main([str(config), "--workers", "2", "--out", str(tmp_path / "pool"), "--quiet"]) == 0
    pooled = {
        p.stem: json.loads(p.read_text())["result"]
        for p in (tmp_path / "pool" / "runs").glob("*.json")
    }
    assert pooled == local
    assert all(r["threads"] == 1 for r in local.values())
    assert local["seed=0"]["torch"] != local["seed=1"]["torch"]
    assert local["seed=0"]["numpy"] != local["seed=1"]["numpy"]
    assert local["seed=0"]["random"] != local["seed=1"]["random"]
    assert (tmp_path / "pool" / "report.json").exists()


def test_failed_runs_are_recorded_and_others_kept(tmp_path, write_module, capsys):
    name = write_module("failing_exp", FAILING)
    out = tmp_path / "out"
    with pytest.raises(ExperimentFailed) as info:
        run_experiment({"experiment": name}, out=out)
    failed = info.value.failed
    assert list(failed) == ["i=1,seed=1", "i=2,seed=2", "i=3,seed=3"]
    assert "RuntimeError: boom in run one" in failed["i=1,seed=1"]
    assert "must return a dict, got list" in failed["i=2,seed=2"]
    assert "not JSON serializable" in failed["i=3,seed=3"]
    assert info.value.results == {"i=0,seed=0": {"ok": True}}
    assert "i=1,seed=1" in str(info.value)
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["i=0,seed=0.json"]
    assert not (out / "report.txt").exists()
    log = (out / "runner.log").read_text()
    assert "boom in run one" in log and "Traceback" in log
    before = _stats((out / "runs").iterdir())
    assert (
        main([str(_write_config(tmp_path / "f.yaml", {"experiment": name})), "--out", str(out)])
        == 1
    )
    err = capsys.readouterr().err
    assert "skipped 1 already done, running 3" in err
    assert "FAILED" in err and "  i=1,seed=1\n" in err and "  i=3,seed=3\n" in err
    assert _stats((out / "runs").iterdir()) == before


def test_a_run_resumes_from_its_checkpoint(tmp_path, write_module):
    name = write_module("checkpointed_exp", CHECKPOINTED)
    out = tmp_path / "out"
    with pytest.raises(ExperimentFailed, match="1 of 2 runs failed"):
        run_experiment({"experiment": name}, out=out, quiet=True)
    assert (out / "checkpoints" / "i=1,seed=1" / "half.txt").exists()
    assert not (out / "checkpoints" / "i=0,seed=0").exists()
    logs = {p.name for p in (out / "tb" / "i=1,seed=1").iterdir()}
    results = run_experiment({"experiment": name}, out=out, quiet=True)
    assert results == {
        "i=0,seed=0": {"i": 0, "resumed_from": ""},
        "i=1,seed=1": {"i": 1, "resumed_from": "half"},
    }
    assert not (out / "checkpoints" / "i=1,seed=1").exists()  # removed with the result saved
    # the resumed run kept the logs of the attempt it continues, and added its own
    assert logs < {p.name for p in (out / "tb" / "i=1,seed=1").iterdir()}


def test_ray_tasks_get_checkpoints_only_on_a_shared_filesystem():
    from experiments.runner.ray import RayBackend

    task = RunTask("m", None, Run("a", 0), "out/tb/a", "out/checkpoints/a")
    shipped = RayBackend(ship_files=True)._placed(task)
    assert shipped.checkpoint_dir is None and shipped.tb_dir == "out/tb/a"
    shared = RayBackend(ship_files=False)._placed(task)
    assert shared.checkpoint_dir == os.path.abspath("out/checkpoints/a")
    assert shared.tb_dir == os.path.abspath("out/tb/a")


def test_changed_config_is_refused_unless_forced(tmp_path):
    out = tmp_path / "out"
    run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    before = _stats((out / "runs").glob("*.json"))
    with pytest.raises(ConfigChangedError, match=r"differs .* at iters, seeds") as info:
        run_experiment(DEMO_SMOKE, ["seeds=[0,1,2]", "iters=30"], tensorboard=False, out=out)
    assert "iters: 20 -> 30" in str(info.value)
    assert (out / "config.yaml").read_text().count("iters: 20") == 1
    results = run_experiment(DEMO_SMOKE, ["seeds=[0,1,2]"], tensorboard=False, out=out, force=True)
    assert len(results) == 6 and "seeds: [0, 1, 2]" in (out / "config.yaml").read_text()
    after = _stats((out / "runs").glob("*.json"))
    assert {k: after[k] for k in before} == before and len(after) == 6


def test_stale_result_with_other_params_is_rerun(tmp_path):
    out = tmp_path / "out"
    first = run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    path = out / "runs" / "sigma=0.1,seed=0.json"
    record = json.loads(path.read_text())
    record["seed"], record["result"] = 99, {"fake": 1}
    path.write_text(json.dumps(record))
    assert run_experiment(DEMO_SMOKE, tensorboard=False, out=out) == first
    assert json.loads(path.read_text())["seed"] == 0


def test_report_only(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(NoResultsError):
        run_experiment(DEMO_SMOKE, out=out, report_only=True)
    results = run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    (out / "demo.png").unlink()
    (out / "demo.md").unlink()
    assert main([str(DEMO_SMOKE), "--out", str(out), "--report-only"]) == 0
    assert (out / "demo.png").exists() and (out / "demo.md").exists()
    assert run_experiment(DEMO_SMOKE, out=out, report_only=True) == results
    (out / "runs" / "sigma=0.5,seed=1.json").unlink()
    partial = run_experiment(DEMO_SMOKE, out=out, report_only=True)
    assert list(partial) == ["sigma=0.1,seed=0", "sigma=0.1,seed=1", "sigma=0.5,seed=0"]
    assert "missing: sigma=0.5,seed=1" in (out / "runner.log").read_text()


def test_bad_runs_are_rejected(tmp_path, write_module):
    name = write_module(
        "dup_exp",
        SLOW.replace(
            "Run.make(i, i=i) for i in range(cfg.n)", "Run('same', i) for i in range(cfg.n)"
        ),
    )
    with pytest.raises(ValueError, match="duplicate run ids: same"):
        run_experiment({"experiment": name}, out=tmp_path / "o")


def test_busy_out_dir_is_refused_but_can_be_reported_on(tmp_path):
    import fcntl

    out = tmp_path / "out"
    results = run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    (out / "demo.md").unlink()
    half_written = out / "runs" / ".sigma=0.5,seed=1.json.123.tmp"
    half_written.write_text("{")
    with open(out / ".lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(OutDirBusyError, match="another runner"):
            run_experiment(DEMO_SMOKE, out=out)
        assert run_experiment(DEMO_SMOKE, out=out, report_only=True) == results
    assert (out / "demo.md").exists()
    assert half_written.exists()  # the other runner's, not stale
    assert "another runner is using" in (out / "runner.log").read_text()
    run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    assert not half_written.exists()  # stale once the lock is free


def test_cli_help_and_list(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for word in [
        "key=value",
        "--workers",
        "--out",
        "--report-only",
        "--quiet",
        "--force",
        "--list",
    ]:
        assert word in text
    assert "tensorboard --logdir" in text and "runs/<id>.json" in text
    assert main(["--list"]) == 0
    listing = capsys.readouterr().out
    assert "experiments.studies.demo" in listing
    experiments, configs = listing.split("configs (")
    for block, marker in ((experiments, "experiments.studies."), (configs, "experiment: ")):
        rows = [line for line in block.splitlines() if marker in line]
        assert len(rows) >= 8 and len({line.index(marker) for line in rows}) == 1  # aligned
    assert main([str(DEMO_SMOKE), "dimm=3", "--out", "unused"]) == 2
    assert "unknown override key 'dimm'" in capsys.readouterr().err


@pytest.mark.slow
def test_kill_and_resume(tmp_path, write_module):
    name = write_module("slow_exp", SLOW)
    config = _write_config(tmp_path / "slow.yaml", {"experiment": name, "n": 6, "sleep": 0.5})
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path / "mods"), str(REPO)]))
    cmd = [sys.executable, "-m", "experiments", str(config), "--out", str(out)]
    proc = subprocess.Popen(
        cmd,
        cwd=tmp_path,
        env=env,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 60
    while len(list((out / "runs").glob("*.json"))) < 2:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    first = sorted((out / "runs").glob("*.json"))
    assert 2 <= len(first) < 6
    for path in first:
        assert json.loads(path.read_text())["result"] == {"i": int(path.stem[2])}
    before = _stats(first)
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"skipped {len(first)} already done, running {6 - len(first)}" in done.stderr
    files = sorted((out / "runs").iterdir())
    assert [p.name for p in files] == [f"i={i},seed={i}.json" for i in range(6)]
    assert {k: v for k, v in _stats(files).items() if k in before} == before
    assert (out / "report.txt").read_text() == "0 1 2 3 4 5"


def test_plotting_helpers(tmp_path):
    from experiments.studies.plotting import (
        format_mean_std,
        markdown_table,
        save_band_plot,
        write_table,
    )

    assert markdown_table(["a", "b"], [[1.23456, "x|y"], [None, 2]]) == (
        "| a    | b    |\n|------|------|\n| 1.23 | x\\|y |\n| None | 2    |\n"
    )
    with pytest.raises(ValueError, match=r"rows\[0\] has 1 cells"):
        markdown_table(["a", "b"], [[1]])
    assert format_mean_std([1.0, 3.0]) == "2 ± 1" and format_mean_std([]) == "n/a"
    text = write_table(tmp_path / "t.md", ["k"], [[0.5]], title="T")
    assert text == (tmp_path / "t.md").read_text() == "## T\n\n| k   |\n|-----|\n| 0.5 |\n"
    path = save_band_plot(tmp_path / "p.png", {"a": [[1, 2, 3], [2, 3, 4]]}, x=[0, 5, 10])
    assert path.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="series 'b'"):
        save_band_plot(tmp_path / "q.png", {"b": [[1, 2, 3]]}, x=[0, 1])
    with pytest.raises(ValueError, match="series 'c': curves must have equal lengths"):
        save_band_plot(tmp_path / "r.png", {"c": [[1, 2, 3], [1, 2]]})
