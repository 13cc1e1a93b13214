"""Every repository path that the configs' comments and the experiments' code name exists.

A path here is a token that starts with a top-level folder of the repository and ends in a file
suffix (``experiments/studies/fig2.py``, ``configs/zoo/ppo_inq.yml``); ``results/`` paths are
outputs and are not checked.
"""

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

from tests import ROOT

_PATH_RE = re.compile(
    r"(?<![\w./-])((?:experiments|configs|tests|rl|projection_layers|docs)/[\w./-]*\w\.(?:py|ya?ml|md|toml))"
)


def _paths_in(text: str) -> set[str]:
    return set(_PATH_RE.findall(text))


def _config_comments(path: Path) -> str:
    return "\n".join(
        line.partition("#")[2] for line in path.read_text(encoding="utf-8").splitlines()
    )


def _python_text(path: Path) -> str:
    """The comments and string constants (docstrings, messages, f-string parts) of a module."""
    source = path.read_text(encoding="utf-8")
    parts = [
        tok.string
        for tok in tokenize.generate_tokens(io.StringIO(source).readline)
        if tok.type == tokenize.COMMENT
    ]
    parts += [
        node.value
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
    ]
    return "\n".join(parts)


def _named() -> list[tuple[str, str]]:
    out = []
    for path in sorted((ROOT / "configs").rglob("*.y*ml")):
        out += [(str(path.relative_to(ROOT)), p) for p in _paths_in(_config_comments(path))]
    for path in sorted((ROOT / "experiments").rglob("*.py")):
        out += [(str(path.relative_to(ROOT)), p) for p in _paths_in(_python_text(path))]
    return out


def test_the_scan_finds_paths():
    named = _named()
    assert ("configs/fig2.yaml", "rl/envs/bitflip.py") in named  # the scan sees comments
    assert any(where.startswith("experiments/") for where, _ in named)  # and the code


@pytest.mark.parametrize(("where", "path"), _named())
def test_named_path_exists(where: str, path: str):
    assert (ROOT / path).exists(), f"{where} names {path}, which does not exist"


def test_the_pattern_skips_outputs_and_placeholders():
    text = "see results/fig2/fig2.md, configs/<study>.yaml and experiments/runner.py"
    assert _paths_in(text) == {"experiments/runner.py"}
