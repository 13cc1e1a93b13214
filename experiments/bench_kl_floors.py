"""How close the diagonal entropy+KL layer can get to the plain parameterisation: floors measured
side by side with it.

Every row times one forward and backward pass, as :mod:`experiments.bench_layers` does (same
inputs, same downstream loss, interleaved rounds, minima), and prints ``proj/plain`` against the
plain parameterisation ``(mean, exp(lam))`` for:

* ``entropy+KL diag``: the layer (``PF.entropy_kl_projection(mean, lam, q_mean, q_std, 0.1,
  0.05)``, its fused kernels);
* ``interface floor``: a C++ autograd node with the layer's interface that reads no input and
  computes nothing, writing its outputs and gradients once (``experiments/probes/kl_floors.cpp``);
  what any fused layer of this interface pays to autograd and the allocator;
* ``traffic floor``: :func:`experiments.bench_layers._kl_traffic_floor`, two native ops that move
  no more memory than a fused diagonal KL layer must;
* ``arithmetic floor``: a C++ node doing only the layer's per-element arithmetic at its
  precision (a log of q's std, a division, exp and expm1 of 2 rho, the mixture's square root
  and log forward; two divisions and the products around them backward), one pass with four
  vectors per iteration, with constants for the per-row values and running sums for the row
  sums: less work than the layer in every respect, so the layer cannot cost less than it.

Float32 only. The probe extension is compiled on the first run (about 30 s). Run:

    python -m experiments.bench_kl_floors                 # batch 1e4, d = 1 6 17 64
    python -m experiments.bench_kl_floors --batches 100 10000 --repeats 25
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import platform
from pathlib import Path
from types import ModuleType

import torch

from experiments import bench_layers as BL
from projection_layers import _kernels

PROBE_SOURCE = Path(__file__).with_name("probes") / "kl_floors.cpp"


@functools.cache
def probe_module() -> ModuleType:
    """The compiled probe extension (built on first use, cached like the layer's kernels)."""
    module = _kernels.build((str(PROBE_SOURCE),), name="projection_layers_kl_floors")
    if module is None:
        raise RuntimeError(f"could not build the probe extension from {PROBE_SOURCE}")
    return module


def _node_case(layer: BL.Case, name: str, attribute: str) -> BL.Case:
    """``layer`` with the probe node ``attribute`` in place of the projection."""

    def proj(*inputs: torch.Tensor) -> BL.Tensors:
        return tuple(getattr(probe_module(), attribute)(*inputs)[:2])

    return dataclasses.replace(layer, name=name, proj=proj)


def cases() -> list[BL.Case]:
    """The layer and its three floors, all against the plain ``(mean, exp(lam))``."""
    by_name = {c.name: c for c in BL.CASES}
    layer = by_name["entropy+KL diag"]
    return [
        layer,
        _node_case(layer, "interface floor", "interface_floor"),
        dataclasses.replace(by_name["E+KL diag floor"], name="traffic floor"),
        _node_case(layer, "arithmetic floor", "arithmetic_floor"),
    ]


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[10_000])
    parser.add_argument("--dims", type=int, nargs="+", default=[1, 6, 17, 64])
    parser.add_argument("--repeats", type=int, default=25)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    probe_module()  # compile before timing
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread, float32, CPU; proj/plain, min of {args.repeats} "
        "interleaved rounds"
    )
    all_cases = cases()
    print(f"{'batch':>8}{'d':>5}" + "".join(f"{c.name:>19}" for c in all_cases))
    rows = []
    for batch in args.batches:
        for d in args.dims:
            cells = []
            for case in all_cases:
                t = BL.time_case(case, batch, d, args.repeats)
                rows.append(dict(layer=case.name, batch=batch, d=d, **t))
                cells.append(f"{t['proj'] / t['plain']:>19.2f}")
            print(f"{batch:>8}{d:>5}" + "".join(cells), flush=True)
    return rows


if __name__ == "__main__":
    main()
