"""Loads the fused CPU kernels of ``projection_layers/csrc`` (compiled on first use).

The kernels are a C++ extension built with :func:`torch.utils.cpp_extension.load` the first time
a projection runs on CPU (about a minute on 2 cores; the build is cached under
``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``, and redone only when a source
changes). It is compiled for the vector instruction set torch itself uses on this CPU (AVX2 or
AVX-512). Without a C++ compiler, or with ``PROJECTION_LAYERS_KERNELS=0`` (read at the first
projection; :func:`set_enabled` switches at run time), the projections run as eager PyTorch (same
results up to rounding, slower); a failed build warns once and falls back the same way.
"""

from __future__ import annotations

import functools
import logging
import os
import sysconfig
import warnings
from pathlib import Path
from types import ModuleType

import torch

SOURCES = (  # and the headers kernels.h, layout.h, vmath.h
    "module.cpp",
    "entropy_diag.cpp",
    "softmax.cpp",
    "softmax_exact.cpp",
    "kl_diag.cpp",
    "kl_diag_exact.cpp",
    "autograd_nodes.cpp",
)
_ISA_FLAGS = {
    "AVX512": ["-mavx512f", "-mavx512dq", "-mavx512vl", "-mavx512bw", "-mfma"],
    "AVX2": ["-mavx2", "-mfma"],
}
_DTYPES = (torch.float32, torch.float64)
log = logging.getLogger(__name__)


_ENABLED: bool | None = None  # None: not read yet


def enabled() -> bool:
    """False when the environment variable ``PROJECTION_LAYERS_KERNELS=0`` asks for eager ops.

    The variable is read once, at the first projection (looking it up costs a few microseconds,
    which a policy pays at every environment step); :func:`set_enabled` switches at run time.
    """
    global _ENABLED
    if _ENABLED is None:
        _ENABLED = os.environ.get("PROJECTION_LAYERS_KERNELS", "1") != "0"
    return _ENABLED


def set_enabled(value: bool | None) -> None:
    """Use the fused kernels (True) or eager PyTorch (False) from now on; None re-reads
    ``PROJECTION_LAYERS_KERNELS`` at the next projection."""
    global _ENABLED
    _ENABLED = None if value is None else bool(value)


def build(
    sources: tuple[str, ...] = SOURCES,
    name: str = "projection_layers_fused",
    isa: str | None = None,
) -> ModuleType | None:
    """Compile (or load the cached build of) ``sources`` from ``csrc`` for ``isa`` ("AVX512",
    "AVX2" or "DEFAULT": generic code; None: the one torch uses here); None, with a warning, on
    failure."""
    from torch.utils import cpp_extension

    if isa is None:
        capability = torch.backends.cpu.get_cpu_capability()
        isa = capability if capability in _ISA_FLAGS else "DEFAULT"
    elif isa not in (*_ISA_FLAGS, "DEFAULT"):
        raise ValueError(f"isa must be one of AVX512, AVX2, DEFAULT, got {isa!r}")
    flags = ["-O3", f"-DCPU_CAPABILITY={isa}", f"-DCPU_CAPABILITY_{isa}", *_ISA_FLAGS.get(isa, [])]
    # the ninja wheel puts its binary next to this interpreter's scripts
    scripts = sysconfig.get_path("scripts")
    path = os.environ.get("PATH", "")
    if scripts and scripts not in path.split(os.pathsep):
        os.environ["PATH"] = scripts + os.pathsep + path
    csrc = Path(__file__).with_name("csrc")
    full_name = f"{name}_{isa.lower()}"
    try:
        built = Path(cpp_extension._get_build_directory(full_name, False), f"{full_name}.so")
        if not built.exists():  # a first build takes a while: say so, so no one thinks it hangs
            log.warning(
                "projection_layers: compiling %s (%s; once, about a minute)", full_name, isa
            )
        return cpp_extension.load(
            name=full_name,
            sources=[str(csrc / s) for s in sources],
            extra_cflags=flags,
            verbose=False,
        )
    except Exception as exc:  # no compiler, no ninja, or a build error: use eager PyTorch
        lines = str(exc).strip().splitlines()
        warnings.warn(
            f"projection_layers: the fused CPU kernels could not be built "
            f"({type(exc).__name__}: {lines[-1] if lines else ''}); the layers run as eager "
            "PyTorch (same results, slower). PROJECTION_LAYERS_KERNELS=0 skips the build.",
            RuntimeWarning,
            stacklevel=2,
        )
        return None


_load = functools.cache(build)


def kernels_for(*tensors: torch.Tensor) -> ModuleType | None:
    """The kernel module if every tensor is a float32/float64 CPU tensor and kernels are on."""
    if not enabled():
        return None
    for t in tensors:
        if not t.is_cpu or t.dtype not in _DTYPES:
            return None
    return _load()
