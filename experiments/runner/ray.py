"""Runs an experiment's runs on a Ray cluster: `RayBackend`.

The runner keeps everything else: it decides which runs are already done (``<out>/runs/<id>.json``
with the same seed and params is skipped), writes each result atomically as it arrives, and
writes the report. The backend only sends each [`RunTask`][experiments.runner.RunTask] to the
cluster as one Ray task (``num_cpus=1``; the task calls
[`execute_task()`][experiments.runner.execute_task], which sets one torch thread and seeds
torch/numpy/random from the run's seed) and yields the [`RunOutcome`][experiments.runner.RunOutcome]
of each as it finishes.

Files a run writes (TensorBoard logs, saved models) go to the run's ``tb_dir``. By default
(``ship_files=True``) the task writes them into a temporary directory on the worker, returns
them packed with the outcome, and the runner's process unpacks them at ``tb_dir``: everything
lands in the same ``--out`` directory as with local workers, with or without a shared
filesystem. With ``ship_files=False`` the worker writes straight to ``tb_dir`` (made absolute),
which then must be on a filesystem the workers share.

Checkpoints of unfinished runs (``<out>/checkpoints/<id>``, for experiments whose ``run`` takes
``checkpoint_dir``) need that shared filesystem too: with ``ship_files=False`` the workers write
them there (made absolute), so a run cut off with its worker continues from its last checkpoint
when the runner is started again; with ``ship_files=True`` runs get no checkpoint folder and an
interrupted run starts again from the beginning.

Code: the workers must import ``experiments`` (and the experiment module, ``rl``, ...). On a
machine where the package is installed (``pip install -e .``, as on a one-machine cluster started
from the project's venv) nothing is needed; for a remote cluster pass
``runtime_env={"working_dir": "."}`` (Ray uploads the project; see `WORKING_DIR_EXCLUDES`)
or install the package on the nodes.

    python -m experiments configs/appendix_b.yaml --ray-address 10.0.0.1:6379
    from experiments.runner import RayBackend, run_experiment

    run_experiment("configs/appendix_b.yaml", backend=RayBackend("10.0.0.1:6379"))
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
import shutil
import socket
import tarfile
import tempfile
import traceback
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from experiments.extras import require
from experiments.runner.tasks import RunOutcome, RunTask, execute_task

__all__ = ["WORKING_DIR_EXCLUDES", "RayBackend"]

log = logging.getLogger("experiments.runner")

WORKING_DIR_EXCLUDES: tuple[str, ...] = (
    ".git",
    ".venv",
    "results",
    "**/__pycache__",
    "*.egg-info",
    ".pytest_cache",
    ".ruff_cache",
    ".hypothesis",
)
"""Paths left out when ``runtime_env`` has a ``working_dir`` and no ``excludes`` of its own."""


def _pack(directory: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for path in sorted(directory.rglob("*")):
            if path.is_file():
                tar.add(path, arcname=path.relative_to(directory).as_posix(), recursive=False)
    return buf.getvalue()


def _unpack(data: bytes, directory: Path) -> None:
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(directory, filter="data")


def _run_on_worker(task: RunTask, ship_files: bool) -> tuple[RunOutcome, bytes | None, str]:
    """Body of one Ray task: one torch thread, `execute_task()`, files packed if asked.

    Returns:
        ``(outcome, packed tb_dir or None, "host pid")``.
    """
    import torch

    torch.set_num_threads(1)
    where = f"{socket.gethostname()} pid {os.getpid()}"
    if not ship_files or task.tb_dir is None:
        return execute_task(task), None, where
    with tempfile.TemporaryDirectory(prefix="run-") as tmp:
        local = Path(tmp) / "tb"
        outcome = execute_task(dataclasses.replace(task, tb_dir=str(local)))
        packed = _pack(local) if local.is_dir() else None
    return outcome, packed, where


class RayBackend:
    """Executes runs as Ray tasks on an existing cluster (or a local Ray instance).

    Each run is one task with ``num_cpus=num_cpus`` (default 1) and one torch thread, so Ray runs
    as many at once as the cluster has CPUs. Ray does not retry a task whose worker dies; that
    run is reported as failed and the runner's rerun retries it. Closing the iterator early
    (Ctrl-C in the runner) cancels the tasks not yet finished.

    Args:
        address: the cluster's address (``"10.0.0.1:6379"``, ``"ray://host:10001"``, ``"auto"``);
            ``None`` starts a local Ray instance for the duration of `execute()` (or uses
            the one this process has already initialised).
        num_cpus: CPUs reserved per run, ``> 0``.
        runtime_env: Ray runtime environment for the tasks, e.g. ``{"working_dir": "."}``
            (then `WORKING_DIR_EXCLUDES` are added unless it has ``excludes``).
        ship_files: return each run's ``tb_dir`` files with its outcome and write them here
            (see the module docstring); ``False``: workers write ``tb_dir`` themselves.
        init_kwargs: further keyword arguments of ``ray.init`` (e.g. ``num_cpus`` for a local
            instance, ``include_dashboard=False``).

    Raises:
        ValueError: for ``num_cpus <= 0``.
        ModuleNotFoundError: if Ray is not installed (the ``ray`` extra).
    """

    def __init__(
        self,
        address: str | None = None,
        *,
        num_cpus: float = 1.0,
        runtime_env: Mapping[str, Any] | None = None,
        ship_files: bool = True,
        init_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(num_cpus, int | float) or isinstance(num_cpus, bool) or num_cpus <= 0:
            raise ValueError(f"num_cpus must be a number > 0, got {num_cpus!r}")
        require("ray", "RayBackend")
        self.address = address
        self.num_cpus = float(num_cpus)
        self.runtime_env = dict(runtime_env) if runtime_env is not None else None
        self.ship_files = bool(ship_files)
        self.init_kwargs = dict(init_kwargs or {})

    def __repr__(self) -> str:
        return f"RayBackend(address={self.address!r}, num_cpus={self.num_cpus:g})"

    def _runtime_env(self) -> dict[str, Any] | None:
        env = None if self.runtime_env is None else dict(self.runtime_env)
        if env is not None and "working_dir" in env and "excludes" not in env:
            env["excludes"] = list(WORKING_DIR_EXCLUDES)
        return env

    def _init(self, ray: Any) -> bool:
        """Connects to the cluster unless this process already is; returns whether it did."""
        if ray.is_initialized():
            return False
        kwargs: dict[str, Any] = {"log_to_driver": True, **self.init_kwargs}
        env = self._runtime_env()
        if env is not None:
            kwargs["runtime_env"] = env
        ray.init(address=self.address, **kwargs)
        return True

    def execute(self, tasks: Sequence[RunTask]) -> Iterator[RunOutcome]:
        """Submits every task, then yields their outcomes in completion order.

        Args:
            tasks: the runs to execute.

        Returns:
            An iterator of one outcome per task; a task that Ray could not run (a dead worker,
            an import error on the node) yields an outcome with that error.

        Raises:
            ModuleNotFoundError: if ``ray`` is not installed (the ``ray`` extra).
        """
        if not tasks:
            return
        require("ray", "RayBackend")
        import ray

        started = self._init(ray)
        remote = ray.remote(num_cpus=self.num_cpus, max_retries=0)(_run_on_worker)
        if self.runtime_env is not None and not started:
            remote = remote.options(runtime_env=self._runtime_env())
        pending: dict[Any, RunTask] = {}
        try:
            for task in tasks:
                task = self._placed(task)
                pending[remote.remote(task, self.ship_files)] = task
            log.info("submitted %d runs to Ray (%s)", len(pending), self)
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    task = pending.pop(ref)
                    yield self._collect(ray, ref, task)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if started:
                ray.shutdown()

    def _placed(self, task: RunTask) -> RunTask:
        """The task with the paths its worker writes to: absolute on a shared filesystem
        (``ship_files=False``), else no checkpoint folder (it would not outlive the worker)."""
        if self.ship_files:
            return dataclasses.replace(task, checkpoint_dir=None)
        absolute = {
            key: os.path.abspath(value)
            for key in ("tb_dir", "checkpoint_dir")
            if (value := getattr(task, key)) is not None
        }
        return dataclasses.replace(task, **absolute)

    def _collect(self, ray: Any, ref: Any, task: RunTask) -> RunOutcome:
        try:
            outcome, packed, where = ray.get(ref)
        except Exception as e:
            text = "".join(traceback.format_exception(e))
            return RunOutcome(task.run.id, None, f"Ray task failed:\n{text}", 0.0)
        log.info("run %s ran on Ray worker %s", task.run.id, where)
        if packed is not None and task.tb_dir is not None:
            try:
                _unpack(packed, Path(task.tb_dir))
            except (OSError, tarfile.TarError) as e:
                log.error(
                    "run %s: could not write its files to %s: %s", task.run.id, task.tb_dir, e
                )
        return outcome
