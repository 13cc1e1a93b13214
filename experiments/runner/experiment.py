"""Loading an experiment from its config, and running it with resume.

`run_experiment()` validates the config, calls ``runs``, skips runs whose result file
``<out>/runs/<id>.json`` already holds the same seed and params, executes the rest through a
`Backend` (each run in a process with one torch thread, torch/numpy/random seeded from
``run.seed``), writes each result atomically as soon as it arrives, and calls ``report`` once
every run has a result.

Resume and changed configs: the resolved config is written to ``<out>/config.yaml``. A later
call whose resolved config differs is refused with `ConfigChangedError` naming the keys
that changed, unless ``force=True``; then ``config.yaml`` is replaced and existing results are
reused for every run whose id, seed and params are unchanged. So put into ``Run.params``
(and into the id, e.g. with `make()`) everything that tells runs apart, and use ``force``
only for changes that leave finished runs valid (more seeds, another plot option).

A run can also resume half-way: an experiment whose ``run`` takes a ``checkpoint_dir``
keyword gets ``<out>/checkpoints/<id>/`` to save its progress in, finds there what an
interrupted attempt left, and continues from it; the folder is removed once the run's result
is saved (see [`execute_task`][experiments.runner.tasks.execute_task]).

Resume, the lock on the output directory and the check of a changed config are one protocol,
kept in one module (which makes it longer than most).
"""

import dataclasses
import importlib
import json
import logging
import math
import os
import shutil
import sys
import time
import types
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiments.registry import EXPERIMENTS
from experiments.runner.config import (
    ConfigError,
    apply_overrides,
    diff_dicts,
    dump_yaml,
    from_dict,
    load_yaml,
    to_dict,
)
from experiments.runner.tasks import Backend, LocalBackend, Run, RunTask

__all__ = [
    "ConfigChangedError",
    "Experiment",
    "ExperimentFailed",
    "NoResultsError",
    "OutDirBusyError",
    "load_experiment",
    "run_experiment",
]

log = logging.getLogger("experiments.runner")


class ConfigChangedError(ConfigError):
    """The resolved config differs from the ``config.yaml`` already in the output directory."""


class OutDirBusyError(RuntimeError):
    """Another runner process holds the lock of the output directory."""


class NoResultsError(FileNotFoundError):
    """``report_only`` found no result for any run of the config in the output directory."""


class ExperimentFailed(RuntimeError):
    """Some runs raised; the others finished and their results are on disk.

    Attributes:
        failed: run id -> formatted traceback, in the order of ``runs(cfg)``.
        results: run id -> result of every run that has one.
    """

    def __init__(self, message: str, failed: dict[str, str], results: dict[str, dict]) -> None:
        super().__init__(message)
        self.failed = failed
        self.results = results


@dataclass(frozen=True)
class Experiment:
    """A loaded experiment: its module and validated config.

    Attributes:
        name: the ``experiment`` value of the config (a registry name or a module path).
        module_name: importable name of the module.
        module: the imported module.
        cfg: the validated Config instance (overrides applied).
        default_out: ``results/<yaml stem>`` for a file, ``results/<name>`` for a mapping.
    """

    name: str
    module_name: str
    module: types.ModuleType
    cfg: Any
    default_out: Path

    def resolved(self) -> dict[str, Any]:
        """The resolved config as written to ``config.yaml``: ``experiment`` plus every field."""
        return {"experiment": self.name, **to_dict(self.cfg)}


def _import_experiment(name: str) -> tuple[str, types.ModuleType]:
    module_name = EXPERIMENTS.get(name, name)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        itself = e.name is not None and (
            module_name == e.name or module_name.startswith(e.name + ".")
        )
        if name in EXPERIMENTS or not itself:
            raise
        raise ConfigError(
            f"unknown experiment {name!r}: not in experiments.registry.EXPERIMENTS "
            f"({', '.join(EXPERIMENTS)}) and not an importable module"
        ) from e
    missing = [a for a in ("runs", "run", "report") if not callable(getattr(module, a, None))]
    cfg_cls = getattr(module, "Config", None)
    if not (isinstance(cfg_cls, type) and dataclasses.is_dataclass(cfg_cls)):
        missing.insert(0, "Config (a dataclass)")
    if missing:
        raise TypeError(
            f"experiment module {module_name!r} does not define {', '.join(missing)}; "
            "see experiments/runner.py for the contract"
        )
    return module_name, module


def load_experiment(
    config: str | os.PathLike | Mapping[str, Any], overrides: Sequence[str] = ()
) -> Experiment:
    """Loads an experiment: reads the YAML, applies overrides and validates the Config.

    Args:
        config: path of a YAML file, or a mapping with the same content. Its ``experiment`` key
            names an entry of [`EXPERIMENTS`][experiments.registry.EXPERIMENTS] or an importable
            module; the other keys are the Config's fields.
        overrides: ``key=value`` strings, dotted keys for nested fields, values parsed as YAML.

    Returns:
        The loaded `Experiment`.

    Raises:
        ConfigError: for a missing or unknown ``experiment``, an unknown key, a wrong type or a
            bad override (the message names the key).
    """
    if isinstance(config, Mapping):
        data = dict(config)
        source = "config"
    else:
        data = load_yaml(config)
        source = os.fspath(config)
    name = data.pop("experiment", None)
    if not isinstance(name, str) or not name:
        raise ConfigError(
            f"{source}: needs a key 'experiment' naming one of {', '.join(EXPERIMENTS)} "
            f"(or an importable module), got {name!r}"
        )
    overrides = list(overrides)
    for item in overrides:
        if item.partition("=")[0].strip() == "experiment":
            raise ConfigError("override key 'experiment' is not allowed; use another config file")
    module_name, module = _import_experiment(name)
    try:
        cfg = from_dict(module.Config, apply_overrides(data, overrides, module.Config))
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from e
    default_out = Path("results") / (name if isinstance(config, Mapping) else Path(source).stem)
    return Experiment(name, module_name, module, cfg, default_out)


def _check_runs(runs: Any, module_name: str) -> list[Run]:
    if not isinstance(runs, (list, tuple)) or not all(isinstance(r, Run) for r in runs):
        raise TypeError(f"{module_name}.runs() must return a list of experiments.runner.Run")
    if not runs:
        raise ValueError(f"{module_name}.runs() returned no runs for this config")
    seen: set[str] = set()
    dupes = sorted({r.id for r in runs if r.id in seen or seen.add(r.id)})
    if dupes:
        raise ValueError(f"{module_name}.runs() returned duplicate run ids: {', '.join(dupes)}")
    for r in runs:
        try:
            json.dumps(r.params)
        except (TypeError, ValueError) as e:
            raise ValueError(f"run {r.id!r}: params are not JSON-serialisable ({e})") from e
    return list(runs)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load_result(path: Path, run: Run) -> dict | None:
    """The stored result of ``run`` if ``path`` holds one for the same seed and params."""
    if not path.exists():
        return None
    try:
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
        result = record["result"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        log.warning("run %s: unreadable result file %s (%s); running it again", run.id, path, e)
        return None
    params = json.loads(json.dumps(run.params))
    if record.get("seed") != run.seed or record.get("params") != params:
        log.warning(
            "run %s: stored result has seed %r params %r, now seed %r params %r; running it again",
            run.id,
            record.get("seed"),
            record.get("params"),
            run.seed,
            params,
        )
        return None
    return result


@contextmanager
def _locked(out: Path, busy_ok: bool = False) -> Iterator[bool]:
    """Holds ``out``'s lock; yields whether it got it (False only with ``busy_ok``)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield True
        return
    with open(out / ".lock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            owner = True
        except BlockingIOError as e:
            if not busy_ok:
                raise OutDirBusyError(
                    f"another runner is using {out} (lock {out / '.lock'})"
                ) from e
            owner = False
        try:
            yield owner
        finally:
            if owner:
                fcntl.flock(f, fcntl.LOCK_UN)


@contextmanager
def _log_to(path: Path) -> Iterator[None]:
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    handler.setLevel(logging.DEBUG)
    old_level = log.level
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(old_level)
        handler.close()


def _check_unchanged(out: Path, resolved: dict[str, Any], force: bool) -> None:
    path = out / "config.yaml"
    if not path.exists():
        return
    old = load_yaml(path)
    changed = diff_dicts(old, resolved)
    if not changed:
        return
    if force:
        log.warning("config changed (%s); going on because force=True", ", ".join(changed))
        return
    lines = [f"  {k}: {_get(old, k)!r} -> {_get(resolved, k)!r}" for k in changed[:20]]
    raise ConfigChangedError(
        f"the resolved config differs from {path} at {', '.join(changed)}:\n"
        + "\n".join(lines)
        + f"\nUse another --out, or --force (force=True) to replace {path.name} and keep the "
        "finished runs whose id, seed and params are unchanged."
    )


def _get(tree: Any, dotted: str) -> Any:
    for part in dotted.split(".") if dotted else []:
        if not isinstance(tree, Mapping) or part not in tree:
            return "<absent>"
        tree = tree[part]
    return tree


def _progress(total: int, initial: int, desc: str, quiet: bool) -> Any:
    from tqdm import tqdm

    disable = quiet or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())
    return tqdm(total=total, initial=initial, desc=desc, unit="run", disable=disable, leave=True)


def run_experiment(
    config: str | os.PathLike | Mapping[str, Any],
    overrides: Sequence[str] = (),
    workers: int = 1,
    out: str | os.PathLike | None = None,
    *,
    backend: Backend | None = None,
    report_only: bool = False,
    force: bool = False,
    quiet: bool = False,
    tensorboard: bool = True,
) -> dict[str, dict]:
    """Runs an experiment (resuming what is already done) and writes its report.

    Output layout under ``out``: ``config.yaml`` (resolved config), ``runs/<id>.json`` (one
    result per finished run: id, seed, params, seconds, result), ``tb/<id>/`` (TensorBoard
    events), ``checkpoints/<id>/`` (the progress of an unfinished run, for experiments whose
    ``run`` takes ``checkpoint_dir``), ``runner.log`` (log with the tracebacks of failed runs),
    and whatever ``report`` writes (PNG figures, markdown tables).

    Args:
        config: YAML path or mapping (see `load_experiment()`).
        overrides: ``key=value`` strings applied on top of the config.
        workers: local processes for `LocalBackend` (1 = in this process). Ignored when
            ``backend`` is given (which then must be left at 1).
        out: output directory; default ``results/<yaml stem>`` (``results/<name>`` for a mapping),
            relative to the working directory.
        backend: where to execute runs; default ``LocalBackend(workers)``.
        report_only: run nothing; call ``report`` on the results already on disk (a warning
            lists missing runs). Allowed while another runner works in ``out``: results are
            written atomically, so the report shows the runs finished so far.
        force: accept a config that differs from ``<out>/config.yaml`` (see module docstring).
        quiet: no progress bar (it is also off when stderr is not a terminal).
        tensorboard: give each run a ``SummaryWriter`` at ``<out>/tb/<id>``; else ``None``.

    Returns:
        Run id -> result dict, for every run of ``runs(cfg)`` (with ``report_only``: every run
        with a result on disk), in that order.

    Raises:
        ConfigError: bad config or override (`ConfigChangedError` if it differs from the
            one in ``out``).
        ExperimentFailed: after all runs finished, if some raised; their ids and tracebacks are
            attached and logged, no result file is written for them and no report is made.
        OutDirBusyError: another runner holds ``out`` (not raised with ``report_only``).
        NoResultsError: ``report_only`` and no result on disk.
        ValueError: bad ``workers``, or ``runs(cfg)`` returned bad runs.
    """
    if backend is None:
        backend = LocalBackend(workers)
    elif workers != 1:
        raise ValueError(f"give workers or backend, not both (workers={workers!r})")
    exp = load_experiment(config, overrides)
    cfg, module = exp.cfg, exp.module
    runs = _check_runs(module.runs(cfg), exp.module_name)
    out_dir = Path(out) if out is not None else exp.default_out
    runs_dir = out_dir / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    resolved = exp.resolved()
    with _locked(out_dir, busy_ok=report_only) as owner, _log_to(out_dir / "runner.log"):
        _check_unchanged(out_dir, resolved, force)
        if owner:  # without the lock a .tmp file may be the other runner writing a result
            for stale in runs_dir.glob(".*.tmp"):
                stale.unlink()
        else:
            log.info(
                "%s: another runner is using %s; reporting on its finished runs", exp.name, out_dir
            )
        done: dict[str, dict] = {}
        for r in runs:
            result = _load_result(runs_dir / f"{r.id}.json", r)
            if result is not None:
                done[r.id] = result
        if report_only:
            if not done:
                raise NoResultsError(
                    f"--report-only: no results in {runs_dir} for the runs of this config"
                )
            missing = [r.id for r in runs if r.id not in done]
            if missing:
                log.warning(
                    "%s: report on %d of %d runs; missing: %s",
                    exp.name,
                    len(done),
                    len(runs),
                    ", ".join(missing),
                )
            results = {r.id: done[r.id] for r in runs if r.id in done}
            module.report(cfg, results, out_dir)
            log.info("%s: report written to %s", exp.name, out_dir)
            return results
        _atomic_write_text(out_dir / "config.yaml", dump_yaml(resolved))
        todo = [r for r in runs if r.id not in done]
        log.info(
            "%s: %d runs, skipped %d already done, running %d on %r; out: %s",
            exp.name,
            len(runs),
            len(done),
            len(todo),
            backend,
            out_dir,
        )
        tasks = [
            RunTask(
                exp.module_name,
                cfg,
                r,
                str(out_dir / "tb" / r.id) if tensorboard else None,
                str(out_dir / "checkpoints" / r.id),
            )
            for r in todo
        ]
        by_id = {r.id: r for r in todo}
        failed: dict[str, str] = {}
        start = time.perf_counter()
        with _progress(len(runs), len(done), exp.name, quiet) as bar:
            for outcome in backend.execute(tasks):
                r = by_id[outcome.run_id]
                if outcome.error is None and outcome.result_json is not None:
                    result = json.loads(outcome.result_json)
                    record = {
                        "id": r.id,
                        "seed": r.seed,
                        "params": r.params,
                        "seconds": round(outcome.seconds, 3),
                        "result": result,
                    }
                    _atomic_write_text(runs_dir / f"{r.id}.json", json.dumps(record, indent=1))
                    shutil.rmtree(out_dir / "checkpoints" / r.id, ignore_errors=True)
                    done[r.id] = result
                    log.debug("run %s done in %.2f s", r.id, outcome.seconds)
                else:
                    failed[r.id] = outcome.error or "no result and no error"
                    log.error(
                        "run %s failed after %.2f s:\n%s", r.id, outcome.seconds, failed[r.id]
                    )
                bar.update(1)
        elapsed = time.perf_counter() - start
        if failed:
            order = [r.id for r in runs if r.id in failed]
            message = (
                f"{exp.name}: {len(failed)} of {len(runs)} runs failed: {', '.join(order)} "
                f"(tracebacks in {out_dir / 'runner.log'}); the other results are saved, rerun "
                "the same command to retry the failed runs"
            )
            log.error(message)
            results = {r.id: done[r.id] for r in runs if r.id in done}
            raise ExperimentFailed(message, {k: failed[k] for k in order}, results)
        log.info("%s: %d runs finished in %s", exp.name, len(todo), _duration(elapsed))
        results = {r.id: done[r.id] for r in runs}
        module.report(cfg, results, out_dir)
        log.info("%s: report written to %s", exp.name, out_dir)
        return results


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    minutes = math.floor(seconds / 60)
    return f"{minutes} min {seconds - 60 * minutes:.0f} s"
