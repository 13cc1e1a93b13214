"""The README's set-up commands are the ones CI runs, and its first example gives what it says.

tests/test_docs.py runs every code block of the README and docs/ and checks every path they name.
"""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _commands():
    return re.findall(r"^    (python3 -m venv \.venv && .*)$", README, flags=re.M)


def test_readme_opens_with_the_main_job_and_the_test_command():
    main_job, tests = _commands()[:2]
    assert "pip install torch==2.13.0 && pip install -e" in main_job
    assert "python -m experiments configs/" in main_job
    assert tests.endswith("python -m pytest -q")
    config = re.search(r"python -m experiments (configs/\S+\.yaml)", main_job).group(1)
    assert (ROOT / config).is_file(), config


def test_ci_runs_the_readme_test_command_verbatim():
    out = subprocess.run(
        ["sed", "-n", r"s/^    \(python3 -m venv .venv && .*pytest.*\)$/\1/p", "README.md"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    assert out and out[0] == _commands()[1]
    assert 'bash -c "$TEST_COMMAND"' in (ROOT / ".ci" / "run").read_text()


def test_projection_layers_example_runs():
    block = re.findall(r"```python\n(.*?)```", README, flags=re.S)[0]
    assert "GaussianEntropyKLProjection" in block
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    pf = namespace["PF"]
    assert float(pf.softmax_entropy(namespace["log_p"]).min()) >= 0.5 - 1e-5
    assert float(pf.gaussian_entropy_diag(namespace["std"]).min()) >= -1e-5


def test_readme_stays_short_and_cites_the_paper():
    assert len(README.splitlines()) <= 260
    assert "Constraint-Space Projection Direct Policy Search" in README
    assert "shared/" not in README
