"""Which optional extra of the project installs a module, so that a missing one is reported as
the command that installs it (``pip install -e ".[bbob]"``) rather than as a bare
``ModuleNotFoundError``."""

from __future__ import annotations

import importlib.util
import re

__all__ = ["EXTRA_OF", "install_hint", "missing_module", "require"]

EXTRA_OF: dict[str, tuple[str, ...]] = {
    "numpy": ("rl",),
    "gymnasium": ("rl",),
    "stable_baselines3": ("rl",),
    "sb3_contrib": ("rl",),
    "tensorboard": ("rl",),
    "yaml": ("rl",),
    "matplotlib": ("rl",),
    "tqdm": ("rl",),
    "rliable": ("rl",),
    "arch": ("rl",),
    "pandas": ("rl",),
    "mujoco": ("mujoco",),
    "moviepy": ("video",),
    "ray": ("ray",),
    "rl_zoo3": ("zoo",),
    "cocoex": ("bbob",),
    "cocopp": ("bbob",),
    "cma": ("bbob", "peers"),
    "scipy": ("peers",),
    "sklearn": ("peers",),
    "cv2": ("peers",),
    "pygame": ("peers",),
}
"""Top-level module -> the extras of ``pyproject.toml`` that install it (the first is named in
hints)."""

_MISSING_RE = re.compile(r"ModuleNotFoundError: (?:No module named|.* needs the module) '([^']+)'")


def install_hint(module: str) -> str:
    """The sentence that says how to install ``module`` (a dotted name is cut to its top level):
    ``pip install -e ".[bbob]"`` for a module of an extra, ``pip install <module>`` otherwise."""
    top = module.split(".")[0]
    extras = EXTRA_OF.get(top)
    if not extras:
        return f"install the package that provides {top!r}"
    others = "".join(f' (or ".[{e}]")' for e in extras[1:])
    return f'pip install -e ".[{extras[0]}]"{others}'


def missing_module(traceback_text: str) -> str | None:
    """The module a formatted traceback failed to import (its last ``ModuleNotFoundError``), or
    ``None``."""
    found = _MISSING_RE.findall(traceback_text)
    return found[-1] if found else None


def require(module: str, what: str) -> None:
    """Raises a `ModuleNotFoundError` naming ``what`` needs ``module`` and how to install it, if
    ``module`` cannot be imported.

    Args:
        module: the top-level module, e.g. ``"cma"``.
        what: what needs it, e.g. ``"CMA-ES"``.
    """
    if importlib.util.find_spec(module) is None:
        raise ModuleNotFoundError(
            f"{what} needs the module {module!r}: {install_hint(module)}", name=module
        )
