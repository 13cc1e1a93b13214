"""Shared pytest setup: one torch thread; a fixture that writes importable helper modules."""

import importlib
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def write_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Callable[[str, str], str]:
    """Returns ``make(name, source)``: writes ``<tmp>/mods/<name>.py`` importable by this process
    and by spawned workers (``sys.path`` is passed on), and returns ``name``."""
    mods = tmp_path / "mods"
    mods.mkdir(exist_ok=True)
    monkeypatch.syspath_prepend(str(mods))

    def make(name: str, source: str) -> str:
        (mods / f"{name}.py").write_text(textwrap.dedent(source))
        sys.modules.pop(name, None)
        importlib.invalidate_caches()
        return name

    return make
