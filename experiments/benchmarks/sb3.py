"""Throughput of PPO vs PPO-Inq, TRPO vs TRPO-Inq and PPO vs PPOProj (SB3), side by side in one
process.

Each pair trains for the same number of steps with the same seed and SB3 defaults (one
``DummyVecEnv``, one torch thread). Repetitions alternate the order (base first, then Inq first)
so that drifting machine load hits both; the table gives the median steps/s of each and the
median over repetitions of the per-repetition ratio Inq / base. The time of ``learn`` is measured,
construction excluded; it includes the rollouts, the updates and, for Inq, the schedule callback
and its per-iteration metrics. Steps/s are by process CPU time (one torch thread, so CPU time is
the work done; on a shared machine wall time mostly measures the other processes), with the
wall-clock ratio beside it.

``--envs`` takes gymnasium ids (``MlpPolicy``) and the cases of `CASES`, one per action or
observation space beyond ``Box``/``Discrete``: gSDE, ``MultiDiscrete``, ``MultiBinary``, a
GoalEnv-style dict observation (``MultiInputPolicy``) and images (``CnnPolicy``).

By default the Inq variants use their default schedule (the bound falls from about the initial
policy's entropy, so early updates hit it); ``--inactive`` sets a bound below every entropy
(``entropy_start = entropy_end = -50``, the policy then only checks it), which isolates the fixed
cost of the wrapper from the cost of the projection layer itself. ``--softmax-method`` picks the
soft-max projection of the ``Discrete`` cases (``policy_kwargs={"softmax_method": ...}``; the
policy's default otherwise).

``--pairs PPOProj`` compares SB3's ``PPO`` with [`PPOProj`][rl.ppo_proj.PPOProj] at its defaults
(the per-state trust region, the regression term and the line search; the same entropy schedule
as PPO-Inq, so ``--inactive`` applies to it too); in the table it is the variant of base ``PPO``.
``--pairs PPOProj-compile`` is the same with ``compile_projection=True``: its time includes
compiling (in this process, ``TORCHINDUCTOR_COMPILE_THREADS=1``, so that the CPU time counts it);
the first repetition compiles from scratch, later ones find inductor's on-disk cache.

Usage:

```
python -m experiments.benchmarks.sb3 [--steps 10000] [--reps 3] [--envs CartPole-v1 Pendulum-v1]
                                [--inactive] [--softmax-method tempered]
python -m experiments.benchmarks.sb3 --envs Pendulum-v1-gSDE MultiDiscrete MultiBinary \
                                BitFlipping-dict FakeImage-cnn
python -m experiments.benchmarks.sb3 --pairs PPOProj --envs Pendulum-v1
```

"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from experiments.studies.sb3_variants import make_variant
from projection_layers.functional import METHODS

PAIRS = ("PPO", "TRPO", "PPOProj", "PPOProj-compile")
"""The pairs: the base algorithm and its variant (`VARIANTS`)."""
DEFAULT_PAIRS = ("PPO", "TRPO")
VARIANTS = {
    "PPO": ("PPO", "PPO-Inq"),
    "TRPO": ("TRPO", "TRPO-Inq"),
    "PPOProj": ("PPO", "PPOProj"),
    "PPOProj-compile": ("PPO", "PPOProj-compile"),
}
"""``pair -> (base, variant)``, names of `make_variant()` or ``"PPOProj"``."""


def _sb3_env(name: str, **kwargs: Any) -> Callable[[], Any]:
    def make() -> Any:
        from stable_baselines3.common import envs

        return getattr(envs, name)(**kwargs)

    return make


CASES: dict[str, tuple[Callable[[], Any], str, dict[str, Any]]] = {
    "Pendulum-v1-gSDE": (lambda: "Pendulum-v1", "MlpPolicy", {"use_sde": True}),
    "MultiDiscrete": (_sb3_env("IdentityEnvMultiDiscrete", dim=4), "MlpPolicy", {}),
    "MultiBinary": (_sb3_env("IdentityEnvMultiBinary", dim=4), "MlpPolicy", {}),
    "BitFlipping-dict": (_sb3_env("BitFlippingEnv", n_bits=4), "MultiInputPolicy", {}),
    "FakeImage-cnn": (
        _sb3_env("FakeImageEnv", screen_height=36, screen_width=36, n_channels=1),
        "CnnPolicy",
        {},
    ),
}
"""Benchmark cases beyond gymnasium ids: ``name -> (env factory, policy, base-class kwargs)``.
SB3's own test environments: ``IdentityEnvMultiDiscrete(4)`` (``MultiDiscrete([4, 4])``),
``IdentityEnvMultiBinary(4)``, ``BitFlippingEnv(n_bits=4)`` (dict observations, ``Discrete(4)``
actions), ``FakeImageEnv`` (36x36x1 images, ``Discrete(6)``); gSDE on Pendulum."""


def time_learn(
    algo: str, env_id: str, steps: int, seed: int, inq_kwargs: dict[str, Any]
) -> tuple[float, float]:
    """CPU and wall seconds spent in ``learn(steps)`` of one variant (construction excluded).

    Args:
        algo: a variant of [`ALGOS`][experiments.studies.sb3_variants.ALGOS], ``"PPOProj"``
            (PPO's keyword arguments and ``inq_kwargs``, as ``PPO-Inq``) or
            ``"PPOProj-compile"`` (the same with ``compile_projection=True``).
        env_id: a gymnasium id or a name of `CASES`.
        steps: total timesteps.
        seed: seed of the algorithm.
        inq_kwargs: extra keyword arguments of an ``-Inq`` variant.

    Returns:
        ``(cpu_seconds, wall_seconds)`` of ``learn``.
    """
    make_env, policy, kwargs = CASES.get(env_id, (lambda: env_id, "MlpPolicy", {}))
    if algo in ("PPOProj", "PPOProj-compile"):
        extra = {"compile_projection": True} if algo == "PPOProj-compile" else {}
        model = _ppo_proj(make_env(), seed, kwargs, {**inq_kwargs, **extra}, policy)
    else:
        model = make_variant(
            algo, make_env(), seed=seed, kwargs=kwargs, inq_kwargs=inq_kwargs, policy=policy
        )
    cpu, wall = time.process_time(), time.perf_counter()
    model.learn(steps)
    return time.process_time() - cpu, time.perf_counter() - wall


def _ppo_proj(
    env: Any, seed: int, kwargs: dict[str, Any], inq_kwargs: dict[str, Any], policy: str
) -> Any:
    import rl

    kw = {**kwargs, **inq_kwargs}
    kw["policy_kwargs"] = {**kwargs.get("policy_kwargs", {}), **inq_kwargs.get("policy_kwargs", {})}
    return rl.PPOProj(policy, env, seed=seed, device="cpu", verbose=0, **kw)


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    """Run the benchmark and print the table.

    Args:
        argv: command-line arguments (``sys.argv[1:]`` if None).

    Returns:
        One row per (env, pair): steps/s of base and Inq, their ratio, the cost in percent.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument(
        "--envs",
        nargs="+",
        default=["CartPole-v1", "Pendulum-v1"],
        help=f"gymnasium ids or cases: {', '.join(CASES)}",
    )
    parser.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS), choices=PAIRS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--inactive", action="store_true", help="Inq with a bound below every entropy (-50 nats)"
    )
    parser.add_argument(
        "--softmax-method",
        choices=METHODS,
        default=None,
        help="soft-max projection of Discrete actions (default: the policy's)",
    )
    args = parser.parse_args(argv)
    if args.steps < 1 or args.reps < 1:
        parser.error("--steps and --reps must be >= 1")

    torch.set_num_threads(1)
    if "PPOProj-compile" in args.pairs:  # compile in this process, so that CPU time counts it
        os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} "
        f"cpus={os.cpu_count()} load1={os.getloadavg()[0]:.2f} | python {platform.python_version()}"
        f" torch {torch.__version__} | torch threads 1 | DummyVecEnv(1) | {args.steps} steps | "
        f"{args.reps} reps, order alternated | Inq bound: "
        f"{'inactive (-50)' if args.inactive else 'default schedule'} | soft-max: "
        f"{args.softmax_method or 'default'}"
    )
    inq_kwargs: dict[str, Any] = (
        {"entropy_start": -50.0, "entropy_end": -50.0} if args.inactive else {}
    )
    if args.softmax_method is not None:
        inq_kwargs["policy_kwargs"] = {"softmax_method": args.softmax_method}
    rows = []
    for env_id in args.envs:
        for pair in args.pairs:
            base_t: list[tuple[float, float]] = []
            inq_t: list[tuple[float, float]] = []
            base, variant = VARIANTS[pair]
            for rep in range(args.reps):
                order = [(base, base_t), (variant, inq_t)]
                for algo, out in order if rep % 2 == 0 else order[::-1]:
                    out.append(time_learn(algo, env_id, args.steps, args.seed + rep, inq_kwargs))
            ratios = [b[0] / i[0] for b, i in zip(base_t, inq_t, strict=True)]
            wall_ratios = [b[1] / i[1] for b, i in zip(base_t, inq_t, strict=True)]
            ratio = statistics.median(ratios)
            rows.append(
                {
                    "env": env_id,
                    "pair": pair,
                    "variant": variant,
                    "base_steps_per_s": args.steps / statistics.median(t[0] for t in base_t),
                    "inq_steps_per_s": args.steps / statistics.median(t[0] for t in inq_t),
                    "ratio": ratio,
                    "cost_percent": 100.0 * (1.0 - ratio),
                    "wall_ratio": statistics.median(wall_ratios),
                    "ratios": ratios,
                }
            )
    print()
    print(
        "| env | base | variant | base steps/s (CPU) | variant steps/s (CPU) | variant/base | "
        "cost | variant/base (wall) | per-rep ratios (CPU) |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---|")
    for r in rows:
        per_rep = ", ".join(f"{x:.3f}" for x in r["ratios"])  # type: ignore[attr-defined]
        print(
            f"| {r['env']} | {VARIANTS[r['pair']][0]} | {r['variant']} | "
            f"{r['base_steps_per_s']:.0f} | "
            f"{r['inq_steps_per_s']:.0f} | {r['ratio']:.3f} | {r['cost_percent']:+.1f}% | "
            f"{r['wall_ratio']:.3f} | {per_rep} |"
        )
    return rows


if __name__ == "__main__":
    main()
