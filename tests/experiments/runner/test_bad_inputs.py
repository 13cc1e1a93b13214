"""Bad inputs end in ``error: ...`` (rc 2) before any run starts, corrupt records are rerun, a
missing extra is named with its install command, and reports are written atomically."""

import json
import logging
import subprocess
import sys
import textwrap

import pytest

from experiments.__main__ import main
from experiments.extras import EXTRA_OF, install_hint, missing_module
from experiments.runner import (
    ExperimentFailed,
    NoResultsError,
    OutDirError,
    load_experiment,
    run_experiment,
)
from experiments.runner.config import ConfigError
from experiments.runner.files import atomic_write, atomic_write_text
from tests import ROOT
from tests.experiments.runner.test_runner import INDEXED_RUNS

DEMO_SMOKE = ROOT / "configs" / "demo_smoke.yaml"
FIG2_SMOKE = ROOT / "configs" / "fig2_smoke.yaml"
APPENDIX_B_SMOKE = ROOT / "configs" / "appendix_b_smoke.yaml"


@pytest.mark.parametrize(
    ("config", "override", "key", "allowed"),
    [
        (FIG2_SMOKE, "trpo.n_stepz=64", "trpo.n_stepz", "n_steps"),
        (FIG2_SMOKE, "ppo.n_epoch=3", "ppo.n_epoch", "n_epochs"),
        (FIG2_SMOKE, "ppo.policy_kwargs={net_arc: [8]}", "ppo.policy_kwargs.net_arc", "net_arch"),
        (
            APPENDIX_B_SMOKE,
            "trpo_env={Hopper-v5: {target_k: 0.1}}",
            "trpo_env.Hopper-v5",
            "target_kl",
        ),
    ],
)
def test_sb3_keyword_typos_fail_at_load_naming_the_key(config, override, key, allowed):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as info:
        load_experiment(config, [override])
    assert allowed in str(info.value)  # the allowed keys are listed


def test_sb3_keyword_typo_fails_before_any_run(tmp_path, capsys):
    out = tmp_path / "fig2"
    assert main([str(FIG2_SMOKE), "trpo.n_stepz=64", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "trpo.n_stepz" in err and "n_steps" in err
    assert not out.exists()  # nothing ran, so the fixed config needs no --force
    load_experiment(FIG2_SMOKE, ["trpo.n_steps=64", "ppo.policy_kwargs={net_arch: [8]}"])


def test_a_record_without_its_result_keys_is_rerun(tmp_path):
    out = tmp_path / "out"
    first = run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    path = out / "runs" / "sigma=0.1,seed=0.json"
    record = json.loads(path.read_text())
    del record["result"]["final_f"]
    path.write_text(json.dumps(record))
    partial = run_experiment(DEMO_SMOKE, out=out, report_only=True)
    assert "sigma=0.1,seed=0" not in partial and len(partial) == len(first) - 1
    log = (out / "runner.log").read_text()
    assert "is corrupt (its result lacks final_f)" in log
    assert run_experiment(DEMO_SMOKE, tensorboard=False, out=out) == first
    assert "final_f" in json.loads(path.read_text())["result"]


def test_a_result_that_is_not_a_mapping_is_rerun(tmp_path):
    out = tmp_path / "out"
    first = run_experiment(DEMO_SMOKE, tensorboard=False, out=out)
    path = out / "runs" / "sigma=0.1,seed=0.json"
    record = json.loads(path.read_text())
    record["result"] = [1, 2]
    path.write_text(json.dumps(record))
    assert run_experiment(DEMO_SMOKE, tensorboard=False, out=out) == first


LACKING = (
    INDEXED_RUNS.format(n=2)
    + """
    RESULT_KEYS = ("score",)

    def run(cfg, run, writer):
        return {"score": 1.0} if run.seed == 0 else {"scor": 1.0}

    def report(cfg, results, outdir):
        pass
"""
)


def test_a_run_whose_result_lacks_a_declared_key_fails(tmp_path, write_module):
    name = write_module("lacking_exp", LACKING)
    with pytest.raises(ExperimentFailed) as info:
        run_experiment({"experiment": name}, out=tmp_path / "o", tensorboard=False)
    assert list(info.value.failed) == ["i=1,seed=1"]
    assert "without the keys score" in info.value.failed["i=1,seed=1"]
    assert not (tmp_path / "o" / "runs" / "i=1,seed=1.json").exists()


def test_out_naming_a_file_is_a_clean_error(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    with pytest.raises(OutDirError, match="is a file"):
        run_experiment(DEMO_SMOKE, out=target)
    assert main([str(DEMO_SMOKE), "--out", str(target)]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert target.read_text() == "x"


def test_a_folder_as_the_config_is_a_clean_error(tmp_path, capsys):
    assert main([str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "is a directory, not a YAML file" in capsys.readouterr().err


def test_non_utf8_yaml_is_a_clean_error(tmp_path, capsys):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("experiment: demo\n# caf\xe9\n".encode("latin-1"))
    assert main([str(path), "--out", str(tmp_path / "o")]) == 2
    assert "not UTF-8 text" in capsys.readouterr().err


def test_a_module_that_is_no_experiment_is_a_clean_error(tmp_path, capsys):
    path = tmp_path / "os.yaml"
    path.write_text("experiment: os\n")
    assert main([str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "'os'" in err and "Config" in err
    assert "experiments/runner.py" not in err
    with pytest.raises(TypeError):  # also a TypeError, as it was
        load_experiment(path)


def test_report_only_on_a_missing_folder_writes_nothing(tmp_path, capsys):
    out = tmp_path / "never_ran"
    with pytest.raises(NoResultsError, match="nothing to report"):
        run_experiment(DEMO_SMOKE, out=out, report_only=True)
    assert main([str(DEMO_SMOKE), "--out", str(out), "--report-only"]) == 2
    assert "nothing to report" in capsys.readouterr().err
    assert not out.exists()


def test_report_lines_are_printed_once(tmp_path, capsys):
    out = tmp_path / "out"
    run_experiment(DEMO_SMOKE, tensorboard=False, out=out, quiet=True)
    capsys.readouterr()
    root = logging.StreamHandler(sys.stderr)  # what a library's logging.basicConfig() adds
    logging.getLogger().addHandler(root)
    try:
        assert main([str(DEMO_SMOKE), "--out", str(out), "--report-only"]) == 0
    finally:
        logging.getLogger().removeHandler(root)
    assert capsys.readouterr().err.count("report written to") == 1


MISSING_EXTRA = (
    INDEXED_RUNS.format(n=3)
    + """
    def run(cfg, run, writer):
        if run.seed == 2:
            import not_a_module_of_this_project  # noqa: F401
        raise ModuleNotFoundError("No module named 'cocoex'", name="cocoex")

    def report(cfg, results, outdir):
        pass
"""
)


def test_the_summary_names_a_missing_module_and_its_extra(tmp_path, write_module, capsys):
    name = write_module("missing_extra_exp", MISSING_EXTRA)
    config = tmp_path / "c.yaml"
    config.write_text(f"experiment: {name}\n")
    assert main([str(config), "--out", str(tmp_path / "o"), "--no-tensorboard"]) == 1
    err = capsys.readouterr().err
    assert "3 of 3 runs failed" in err
    assert "2 of them could not import 'cocoex': pip install -e \".[bbob]\"" in err
    assert "1 of them could not import 'not_a_module_of_this_project'" in err


def test_install_hints_name_extras_of_the_project():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    assert {e for names in EXTRA_OF.values() for e in names} <= set(extras)
    assert install_hint("cma") == 'pip install -e ".[bbob]" (or ".[peers]")'
    assert missing_module("x\nModuleNotFoundError: No module named 'ray'\n") == "ray"
    assert missing_module("ValueError: no") is None


def test_missing_cma_and_ray_say_what_to_install(monkeypatch, capsys):
    import importlib.util

    from experiments.benchmarks import search_cost
    from experiments.runner import RayBackend
    from experiments.tools.cma_es import CMAES

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n in ("cma", "ray") else real(n, *a)
    )
    with pytest.raises(ModuleNotFoundError, match=r"CMA-ES .*needs the module .cma.*\.\[bbob\]"):
        CMAES([0.0, 0.0], 1.0, 4, 0)
    with pytest.raises(SystemExit) as info:
        search_cost.main(["--dims", "2"])
    assert info.value.code == 2
    assert ".[bbob]" in capsys.readouterr().err
    with pytest.raises(ModuleNotFoundError, match=r"RayBackend needs .*\.\[ray\]"):
        RayBackend()


def test_a_script_without_a_main_guard_is_told_why(tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text(
        textwrap.dedent(
            f"""
            from experiments.runner import run_experiment
            run_experiment({str(DEMO_SMOKE)!r}, workers=2, out={str(tmp_path / "o")!r},
                           tensorboard=False, quiet=True)
            """
        )
    )
    proc = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env={**__import__("os").environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode != 0
    assert 'if __name__ == "__main__":' in proc.stderr
    assert "OutDirBusyError" not in proc.stderr


def test_report_files_are_replaced_atomically(tmp_path):
    path = tmp_path / "sub" / "table.md"
    atomic_write_text(path, "old")

    def fail(f):
        f.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, fail)
    assert path.read_text() == "old"  # the reader never sees half a file
    assert sorted(p.name for p in path.parent.iterdir()) == ["table.md"]  # no temporary left


def test_reports_go_through_the_atomic_writes(tmp_path, monkeypatch):
    import os

    replaced = []
    real = os.replace
    monkeypatch.setattr(
        os, "replace", lambda a, b: replaced.append(os.path.basename(b)) or real(a, b)
    )
    run_experiment(DEMO_SMOKE, tensorboard=False, out=tmp_path / "o", quiet=True)
    assert {"demo.md", "demo.png", "config.yaml"} <= set(replaced)
