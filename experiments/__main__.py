"""Command line of the experiment runner: ``python -m experiments CONFIG.yaml [key=value ...]``."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from experiments.registry import EXPERIMENTS
from experiments.runner.config import ConfigError, load_yaml

DESCRIPTION = """\
Run an experiment from a YAML config: validate it against the experiment's Config dataclass,
apply key=value overrides, execute its runs (skipping those already done in the output
directory), then write the report (PNG figures, markdown table).
"""

EPILOG = """\
overrides:
  key=value pairs after the config; dotted keys reach nested configs, values are parsed as
  YAML:  seeds=[0,1,2]  net.width=64  lr=3e-4  name="a b"  opt=   (empty value = null)

outputs (under --out, default results/<config stem>):
  config.yaml       the resolved config; a changed config is refused unless --force
  runs/<id>.json    one result per finished run, written atomically; rerunning the same
                    command skips these (resume after an interruption)
  tb/<id>/          TensorBoard logs:  tensorboard --logdir results/<config stem>/tb
  runner.log        log, including the tracebacks of failed runs
  *.png, *.md       the experiment's report

exit status: 0 all runs done and reported; 1 some runs failed (listed; the others are saved);
2 bad command line or config; 130 interrupted (Ctrl-C; rerun to resume).

examples:
  python -m experiments configs/demo.yaml
  python -m experiments configs/demo.yaml seeds=[0,1,2,3] --workers 2 --out results/demo4
  python -m experiments configs/demo.yaml --report-only
  python -m experiments --list
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m experiments`` (documents every option)."""
    parser = argparse.ArgumentParser(
        prog="python -m experiments",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("config", nargs="?", help="YAML config, e.g. configs/demo.yaml")
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="config overrides (see below)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="local worker processes (default 1: run in this process)",
    )
    parser.add_argument(
        "--out", metavar="DIR", help="output directory (default results/<config stem>)"
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="run on this Ray cluster (e.g. 10.0.0.1:6379 or auto; one CPU per run) instead of "
        "local workers; needs ray installed",
    )
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing; write the report from the results already in the output directory",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="accept a config that differs from <out>/config.yaml; finished runs whose id, seed "
        "and params are unchanged are kept",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--no-tensorboard", action="store_true", help="do not write TensorBoard logs"
    )
    parser.add_argument(
        "--list", action="store_true", help="list registered experiments and configs, then exit"
    )
    return parser


def _list(configs_dir: Path) -> None:
    rows = [(name, module) for name, module in EXPERIMENTS.items()]
    print("experiments (experiments/registry.py):")
    width = max(len(name) for name, _ in rows)
    for name, module in rows:
        print(f"  {name:{width}s}  {module}")
    paths = sorted(configs_dir.glob("*.yaml")) if configs_dir.is_dir() else []
    if not paths:
        return
    print(f"configs ({configs_dir}/):")
    width = max(len(path.as_posix()) for path in paths)
    for path in paths:
        try:
            name = load_yaml(path).get("experiment", "?")
        except (ConfigError, OSError) as e:
            name = f"unreadable: {e}"
        print(f"  {path.as_posix():{width}s}  experiment: {name}")


@contextmanager
def _console_log() -> Iterator[None]:
    """The runner's INFO messages on stderr, printed above the progress bar, not through it."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    logger = logging.getLogger("experiments")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(handler)
    propagate, logger.propagate = logger.propagate, False  # a root handler would repeat them
    try:
        with logging_redirect_tqdm(loggers=[logger]):
            for h in logger.handlers:  # the redirect's handler has no level of its own
                h.setLevel(logging.INFO)
            yield
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _ray_backend(address: str | None) -> Any:
    if address is None:
        return None
    from experiments.runner import RayBackend

    return RayBackend(address)


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line.

    Args:
        argv: arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        The exit status: 0 success, 1 failed runs, 2 bad arguments or config.
    """
    from experiments.runner import (
        ExperimentFailed,
        OutDirBusyError,
        OutDirError,
        run_experiment,
    )

    parser = build_parser()
    args = parser.parse_intermixed_args(argv)
    if args.list:
        _list(Path("configs"))
        return 0
    if args.config is None:
        parser.error("a CONFIG.yaml is required (or --list)")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.ray_address is not None and args.workers != 1:
        parser.error("give --workers or --ray-address, not both")
    try:
        with _console_log():
            run_experiment(
                args.config,
                args.overrides,
                workers=args.workers,
                backend=_ray_backend(args.ray_address),
                out=args.out,
                report_only=args.report_only,
                force=args.force,
                quiet=args.quiet,
                tensorboard=not args.no_tensorboard,
            )
    except (ConfigError, FileNotFoundError, OutDirError, OutDirBusyError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "interrupted: finished runs are saved; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    except ExperimentFailed as e:
        print(f"FAILED: {e}", file=sys.stderr)
        for run_id in e.failed:
            print(f"  {run_id}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
