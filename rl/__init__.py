"""Reinforcement learning on top of `projection_layers`.

Subpackages: [`search`][rl.search] (direct policy search: ProjectionPS, REPS, MORE) and
[`envs`][rl.envs] (BitFlip and the toy objectives). ``rl.PPOInq`` and ``rl.TRPOInq`` (from
[`algos`][rl.algos]) and ``rl.PPOProj`` (from [`ppo_proj`][rl.ppo_proj]) are resolved lazily,
so ``import rl.search`` never imports Stable-Baselines3.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["PPOInq", "PPOProj", "TRPOInq"]

_LAZY = {"PPOInq": "rl.algos", "PPOProj": "rl.ppo_proj", "TRPOInq": "rl.algos"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_LAZY))
