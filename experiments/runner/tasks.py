"""Runs and where they execute: `Run` (one unit of work of an experiment), the task a
backend executes, and `LocalBackend` (this process, or a pool of worker processes with one
torch thread each). The Ray backend is [`ray`][experiments.runner.ray]."""

from __future__ import annotations

import importlib
import inspect
import json
import multiprocessing
import os
import random
import re
import shutil
import threading
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

__all__ = [
    "Backend",
    "LocalBackend",
    "Run",
    "RunOutcome",
    "RunTask",
    "execute_task",
    "has_checkpoint",
    "make_run_id",
    "seed_everything",
    "takes_checkpoint_dir",
]

RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._,=+-]{0,199}$")
"""Allowed run ids: file-name safe, at most 200 characters, not starting with a dot."""

_SEED_LIMIT = 2**32


def make_run_id(params: Mapping[str, Any], seed: int | None = None) -> str:
    """Builds a readable run id that encodes the params, e.g. ``sigma=0.1,dim=5,seed=3``.

    Args:
        params: values that tell the run apart, in the order they should appear. Lists and
            tuples are joined with ``+``; characters outside ``[A-Za-z0-9._+-]`` become ``_``.
        seed: appended last as ``seed=<seed>`` unless ``None``.

    Returns:
        The id (matches `RUN_ID_RE`).

    Raises:
        ValueError: if the id would be empty or longer than 200 characters.
    """

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "+".join(fmt(x) for x in v)
        return re.sub(r"[^A-Za-z0-9._+-]", "_", str(v))

    items = [f"{re.sub(r'[^A-Za-z0-9._+-]', '_', str(k))}={fmt(v)}" for k, v in params.items()]
    if seed is not None:
        items.append(f"seed={seed}")
    run_id = ",".join(items)
    if not RUN_ID_RE.match(run_id):
        raise ValueError(
            f"run id {run_id!r} from params {dict(params)!r} is empty or longer than 200 "
            "characters; pass a shorter explicit id to Run(id=..., seed=..., params=...)"
        )
    return run_id


@dataclass(frozen=True)
class Run:
    """One independent unit of work of an experiment.

    Attributes:
        id: unique, file-name safe name (`RUN_ID_RE`); the result is ``runs/<id>.json``.
        seed: seeds torch, numpy and ``random`` before ``run()``; ``0 <= seed < 2**32``.
        params: JSON-serialisable values that tell this run apart from the others; stored with
            the result and compared on resume.
    """

    id: str
    seed: int
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not RUN_ID_RE.match(self.id):
            raise ValueError(
                f"Run id {self.id!r} is invalid: use 1-200 characters from [A-Za-z0-9._,=+-], "
                "starting with a letter or digit"
            )
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"Run {self.id!r}: seed must be an int, got {self.seed!r}")
        if not 0 <= self.seed < _SEED_LIMIT:
            raise ValueError(f"Run {self.id!r}: seed must be in [0, 2**32), got {self.seed}")
        if not isinstance(self.params, dict):
            raise ValueError(f"Run {self.id!r}: params must be a dict, got {self.params!r}")

    @classmethod
    def make(cls, seed: int, **params: Any) -> Run:
        """A run whose id encodes its params and seed (see `make_run_id()`).

        Args:
            seed: the run's seed.
            **params: the values that tell this run apart, in id order.

        Returns:
            ``Run(make_run_id(params, seed), seed, params)``.
        """
        return cls(make_run_id(params, seed), seed, dict(params))


def seed_everything(seed: int) -> None:
    """Seeds Python's ``random``, numpy's global generator and torch (CPU and CUDA).

    Args:
        seed: an int in ``[0, 2**32)``.
    """
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - seeding the legacy global generator is the point
    torch.manual_seed(seed)


@dataclass(frozen=True)
class RunTask:
    """What a backend needs to execute one run (picklable).

    Attributes:
        module: importable name of the experiment module (``run`` is looked up there).
        cfg: the validated Config instance.
        run: the run to execute.
        tb_dir: TensorBoard log directory for this run, or ``None`` for no writer.
        checkpoint_dir: where the run may save its progress (see `execute_task()`), or ``None``
            for none.
    """

    module: str
    cfg: Any
    run: Run
    tb_dir: str | None
    checkpoint_dir: str | None = None


@dataclass(frozen=True)
class RunOutcome:
    """What a backend yields for one finished task.

    Attributes:
        run_id: the task's ``run.id``.
        result_json: the JSON text of the dict ``run()`` returned, or ``None`` if it failed.
        error: the formatted traceback if it failed, else ``None``.
        seconds: wall time of ``run()``.
    """

    run_id: str
    result_json: str | None
    error: str | None
    seconds: float


def _json_default(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def has_checkpoint(checkpoint_dir: str | os.PathLike | None) -> bool:
    """Whether ``checkpoint_dir`` holds something an interrupted attempt left (a non-empty
    folder)."""
    if checkpoint_dir is None or not os.path.isdir(checkpoint_dir):
        return False
    with os.scandir(checkpoint_dir) as entries:
        return any(True for _ in entries)


def takes_checkpoint_dir(run_fn: Any) -> bool:
    """Whether an experiment's ``run`` accepts a ``checkpoint_dir`` keyword (and so can resume a
    run that was interrupted half-way)."""
    try:
        return "checkpoint_dir" in inspect.signature(run_fn).parameters
    except (TypeError, ValueError):
        return False


def execute_task(task: RunTask) -> RunOutcome:
    """Executes one run where it is called; what every backend runs for every task.

    Sets one torch thread, imports the experiment module, opens a ``SummaryWriter`` at
    ``task.tb_dir``, seeds torch/numpy/random from ``task.run.seed``, calls
    ``run(cfg, run, writer)``, closes the writer and serialises the result. Exceptions are
    caught and returned as the outcome's traceback.

    A ``run`` that also takes a ``checkpoint_dir`` keyword gets ``task.checkpoint_dir``: it may
    save its progress there while it works and, called again for the same run after an
    interruption, continue from what it finds there. The logs of an earlier, interrupted attempt
    are removed first, unless it left a checkpoint (a non-empty ``checkpoint_dir``): then the
    resumed run appends to them. The runner removes the folder once the run's result is saved.

    Args:
        task: the run to execute.

    Returns:
        The outcome; never raises for a failing run (``KeyboardInterrupt`` still propagates).
    """
    start = time.perf_counter()
    try:
        import torch

        torch.set_num_threads(1)
        module = importlib.import_module(task.module)
        kwargs: dict[str, Any] = {}
        if task.checkpoint_dir is not None and takes_checkpoint_dir(module.run):
            kwargs["checkpoint_dir"] = task.checkpoint_dir
        writer = None
        if task.tb_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            if not (kwargs and has_checkpoint(task.checkpoint_dir)):
                shutil.rmtree(task.tb_dir, ignore_errors=True)
            writer = SummaryWriter(log_dir=task.tb_dir)
        try:
            seed_everything(task.run.seed)
            result = module.run(task.cfg, task.run, writer, **kwargs)
        finally:
            if writer is not None:
                writer.close()
        if not isinstance(result, dict):
            raise TypeError(f"{task.module}.run() must return a dict, got {type(result).__name__}")
        text = json.dumps(result, default=_json_default)
        return RunOutcome(task.run.id, text, None, time.perf_counter() - start)
    except Exception:
        return RunOutcome(task.run.id, None, traceback.format_exc(), time.perf_counter() - start)


@runtime_checkable
class Backend(Protocol):
    """Where runs execute. The runner owns resume, result files and the report; a backend only
    executes tasks.

    A backend must call `execute_task()` (or do exactly what it does) once per task, in a
    process where the experiment module is importable and ``tb_dir`` is writable, and yield one
    `RunOutcome` per task as each finishes, in any order. It must not write result files.
    A crash it cannot attribute to a run's own code (a dead worker) is reported as that task's
    error.
    """

    def execute(self, tasks: Sequence[RunTask]) -> Iterator[RunOutcome]:
        """Executes the tasks and yields their outcomes in completion order."""
        ...


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent_pid:
            os._exit(1)


def _init_worker(parent_pid: int) -> None:
    import torch

    torch.set_num_threads(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


class LocalBackend:
    """Runs tasks on this machine: in this process (``workers=1``) or in a process pool.

    With ``workers > 1`` a ``ProcessPoolExecutor`` with the ``spawn`` start method executes the
    tasks; each worker uses one torch thread and exits on its own if the runner process dies.
    With ``workers=1`` the tasks run in the calling process, which also gets one torch thread
    while they run (the previous count is restored afterwards).

    Args:
        workers: number of processes, ``>= 1``.

    Raises:
        ValueError: if ``workers`` is not an int ``>= 1``.
    """

    def __init__(self, workers: int = 1) -> None:
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ValueError(f"workers must be an int >= 1, got {workers!r}")
        self.workers = workers

    def __repr__(self) -> str:
        return f"LocalBackend(workers={self.workers})"

    def execute(self, tasks: Sequence[RunTask]) -> Iterator[RunOutcome]:
        """Executes the tasks and yields their outcomes in completion order.

        Args:
            tasks: the runs to execute.

        Returns:
            An iterator of one outcome per task.
        """
        if not tasks:
            return
        if self.workers == 1:
            import torch

            threads = torch.get_num_threads()
            try:
                for task in tasks:
                    yield execute_task(task)
            finally:
                torch.set_num_threads(threads)
            return
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(tasks)),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        finished = False
        try:
            pending: dict[Future, RunTask] = {pool.submit(execute_task, t): t for t in tasks}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = pending.pop(fut)
                    try:
                        yield fut.result()
                    except Exception as e:
                        text = "".join(traceback.format_exception(e))
                        yield RunOutcome(task.run.id, None, f"worker process failed:\n{text}", 0.0)
            finished = True
        finally:
            pool.shutdown(wait=finished, cancel_futures=True)
