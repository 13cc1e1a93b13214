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

A record is reused only if it is complete: it parses, has the same seed and params, and its
result has every key the experiment declares in ``RESULT_KEYS`` (if it declares them); anything
else is logged as a warning and the run is done again.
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
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiments.extras import install_hint, missing_module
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
from experiments.runner.files import atomic_write_text
from experiments.runner.tasks import Backend, LocalBackend, Run, RunOutcome, RunTask

__all__ = [
    "ConfigChangedError",
    "Experiment",
    "ExperimentFailed",
    "NoResultsError",
    "NotAnExperimentError",
    "OutDirBusyError",
    "OutDirError",
    "load_experiment",
    "run_experiment",
]

log = logging.getLogger("experiments.runner")


class ConfigChangedError(ConfigError):
    """The resolved config differs from the ``config.yaml`` already in the output directory."""


class OutDirBusyError(RuntimeError):
    """Another runner process holds the lock of the output directory."""


class OutDirError(ValueError):
    """The output directory cannot be used (``--out`` names a file)."""


class NotAnExperimentError(ConfigError, TypeError):
    """The ``experiment`` of a config names a module that does not follow the contract of
    [`experiments.runner`][experiments.runner]."""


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
        if not itself:
            raise ModuleNotFoundError(
                f"experiment {name!r} ({module_name}) needs the module {e.name!r}: "
                f"{install_hint(e.name or '')}",
                name=e.name,
            ) from e
        if name in EXPERIMENTS:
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
        raise NotAnExperimentError(
            f"experiment {name!r}: module {module_name!r} does not define {', '.join(missing)}; "
            "an experiment module defines Config, runs, run and report (see the docstring of "
            "experiments.runner)"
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


def _load_result(path: Path, run: Run, result_keys: Sequence[str] = ()) -> dict | None:
    """The stored result of ``run`` if ``path`` holds a complete one for the same seed and
    params (a result with every key of ``result_keys``); else ``None``, with a warning for a
    file that exists."""
    if not path.exists():
        return None
    try:
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
        result = record["result"]
        if not isinstance(result, dict):
            raise TypeError(f"its result is a {type(result).__name__}, not a mapping")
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
    lacking = [k for k in result_keys if k not in result]
    if lacking:
        log.warning(
            "run %s: result file %s is corrupt (its result lacks %s); running it again",
            run.id,
            path,
            ", ".join(lacking),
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
            attached and logged, no result file is written for them and no report is made. Its
            message names a module the runs could not import and the extra that installs it.
        OutDirBusyError: another runner holds ``out`` (not raised with ``report_only``).
        OutDirError: ``out`` names a file.
        NoResultsError: ``report_only`` and no result on disk (a missing ``out`` is left
            missing).
        RuntimeError: when called in a worker process that is importing the calling script
            again (a script without an ``if __name__ == "__main__":`` guard).
        ValueError: bad ``workers``, or ``runs(cfg)`` returned bad runs.
    """
    _refuse_in_spawned_worker()
    if backend is None:
        backend = LocalBackend(workers)
    elif workers != 1:
        raise ValueError(f"give workers or backend, not both (workers={workers!r})")
    exp = load_experiment(config, overrides)
    runs = _check_runs(exp.module.runs(exp.cfg), exp.module_name)
    out_dir = _out_dir(exp, out, create=not report_only)
    with _locked(out_dir, busy_ok=report_only) as owner, _log_to(out_dir / "runner.log"):
        _check_unchanged(out_dir, exp.resolved(), force)
        _clean_or_note_busy(exp, out_dir, owner)
        done = _finished(exp, runs, out_dir / "runs")
        if report_only:
            return _report_finished(exp, runs, done, out_dir)
        atomic_write_text(out_dir / "config.yaml", dump_yaml(exp.resolved()))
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
        start = time.perf_counter()
        bar = _progress(len(runs), len(done), exp.name, quiet)
        with bar:
            failed = _execute(exp, todo, out_dir, backend, tensorboard, done, bar.update)
        if failed:
            _raise_failed(exp, runs, failed, done, out_dir)
        log.info(
            "%s: %d runs finished in %s",
            exp.name,
            len(todo),
            _duration(time.perf_counter() - start),
        )
        results = {r.id: done[r.id] for r in runs}
        _report(exp, results, out_dir)
        return results


_GUARD_HINT = (
    'put the code that calls run_experiment under `if __name__ == "__main__":` (worker processes '
    "are started with spawn and import the calling script again)"
)


def _refuse_in_spawned_worker() -> None:
    """A worker started with spawn imports the main script again: a script that calls
    `run_experiment()` at top level then calls it again in every worker, which would find the
    output directory locked and break the pool. Say so instead.

    While the worker imports the script, ``sys.modules["__mp_main__"]`` is the module being
    imported and not ``sys.modules["__main__"]``; in the parent and once a worker has started,
    the two are the same module (or ``__mp_main__`` is absent)."""
    importing = sys.modules.get("__mp_main__")
    if importing is not None and importing is not sys.modules.get("__main__"):
        raise RuntimeError(
            "run_experiment() was called in a worker process while it imported the calling "
            "script: " + _GUARD_HINT
        )


def _out_dir(exp: Experiment, out: str | os.PathLike | None, create: bool) -> Path:
    """The output directory (``exp.default_out`` unless ``out``), with ``runs/`` created if
    ``create``.

    Raises:
        OutDirError: if it (or ``runs/`` in it) is a file.
        NoResultsError: if not ``create`` and it holds no ``runs/`` folder.
    """
    out_dir = Path(out) if out is not None else exp.default_out
    for path in (out_dir, out_dir / "runs"):
        if path.exists() and not path.is_dir():
            raise OutDirError(f"output directory {path} is a file, not a directory")
    if create:
        (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    elif not (out_dir / "runs").is_dir():
        raise NoResultsError(f"--report-only: nothing to report, {out_dir / 'runs'} does not exist")
    return out_dir


def _clean_or_note_busy(exp: Experiment, out_dir: Path, owner: bool) -> None:
    """With the lock, removes half-written results of an interrupted runner; without it (a
    report beside a running study) leaves them, since they may be the other runner writing."""
    if owner:
        for stale in (out_dir / "runs").glob(".*.tmp"):
            stale.unlink()
    else:
        log.info(
            "%s: another runner is using %s; reporting on its finished runs", exp.name, out_dir
        )


def _finished(exp: Experiment, runs: list[Run], runs_dir: Path) -> dict[str, dict]:
    """Run id -> stored result, for the runs whose record is complete and current."""
    keys = _result_keys(exp)
    done: dict[str, dict] = {}
    for r in runs:
        result = _load_result(runs_dir / f"{r.id}.json", r, keys)
        if result is not None:
            done[r.id] = result
    return done


def _result_keys(exp: Experiment) -> tuple[str, ...]:
    """The keys every result of the experiment has (its optional ``RESULT_KEYS``)."""
    return tuple(getattr(exp.module, "RESULT_KEYS", ()))


def _report_finished(
    exp: Experiment, runs: list[Run], done: dict[str, dict], out_dir: Path
) -> dict[str, dict]:
    """``report_only``: the report on the runs finished so far (a warning lists the others)."""
    if not done:
        raise NoResultsError(
            f"--report-only: no results in {out_dir / 'runs'} for the runs of this config"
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
    _report(exp, results, out_dir)
    return results


def _report(exp: Experiment, results: dict[str, dict], out_dir: Path) -> None:
    exp.module.report(exp.cfg, results, out_dir)
    log.info("%s: report written to %s", exp.name, out_dir)


def _execute(
    exp: Experiment,
    todo: list[Run],
    out_dir: Path,
    backend: Backend,
    tensorboard: bool,
    done: dict[str, dict],
    advance: Any,
) -> dict[str, str]:
    """Executes ``todo`` on ``backend``, saving each result as it arrives (into ``done`` too)
    and calling ``advance(1)`` per run; returns run id -> error of the runs that failed."""
    tasks = [
        RunTask(
            exp.module_name,
            exp.cfg,
            r,
            str(out_dir / "tb" / r.id) if tensorboard else None,
            str(out_dir / "checkpoints" / r.id),
        )
        for r in todo
    ]
    by_id = {r.id: r for r in todo}
    keys = _result_keys(exp)
    failed: dict[str, str] = {}
    for outcome in backend.execute(tasks):
        r = by_id[outcome.run_id]
        error = _outcome_error(outcome, keys)
        if error is None:
            done[r.id] = _save_record(r, outcome, out_dir)
            log.debug("run %s done in %.2f s", r.id, outcome.seconds)
        else:
            failed[r.id] = error
            log.error("run %s failed after %.2f s:\n%s", r.id, outcome.seconds, error)
        advance(1)
    return failed


def _outcome_error(outcome: RunOutcome, result_keys: Sequence[str]) -> str | None:
    """Why an outcome is a failure (its traceback, or the result keys it lacks), else ``None``."""
    if outcome.error is not None:
        return outcome.error
    if outcome.result_json is None:
        return "no result and no error"
    lacking = [k for k in result_keys if k not in json.loads(outcome.result_json)]
    if lacking:
        return f"run() returned a result without the keys {', '.join(lacking)} (RESULT_KEYS)"
    return None


def _save_record(r: Run, outcome: RunOutcome, out_dir: Path) -> dict:
    """Writes the run's record atomically, drops its checkpoint, and returns its result."""
    result = json.loads(outcome.result_json or "null")
    record = {
        "id": r.id,
        "seed": r.seed,
        "params": r.params,
        "seconds": round(outcome.seconds, 3),
        "result": result,
    }
    atomic_write_text(out_dir / "runs" / f"{r.id}.json", json.dumps(record, indent=1))
    shutil.rmtree(out_dir / "checkpoints" / r.id, ignore_errors=True)
    return result


def _failure_causes(errors: Sequence[str]) -> list[str]:
    """What the failed runs' tracebacks have in common that a user can fix: a module they could
    not import (and the extra that installs it), a worker pool that broke."""
    causes = []
    missing = Counter(m for m in map(missing_module, errors) if m is not None)
    for module, count in missing.items():
        causes.append(f"{count} of them could not import {module!r}: {install_hint(module)}")
    broken = sum("BrokenProcessPool" in e for e in errors)
    if broken:
        causes.append(
            f"{broken} of them lost their worker process; if a script started this, " + _GUARD_HINT
        )
    return causes


def _raise_failed(
    exp: Experiment, runs: list[Run], failed: dict[str, str], done: dict[str, dict], out_dir: Path
) -> None:
    order = [r.id for r in runs if r.id in failed]
    causes = "".join(f"; {c}" for c in _failure_causes([failed[k] for k in order]))
    message = (
        f"{exp.name}: {len(failed)} of {len(runs)} runs failed: {', '.join(order)} "
        f"(tracebacks in {out_dir / 'runner.log'}){causes}; the other results are saved, rerun "
        "the same command to retry the failed runs"
    )
    log.error(message)
    results = {r.id: done[r.id] for r in runs if r.id in done}
    raise ExperimentFailed(message, {k: failed[k] for k in order}, results)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    minutes = math.floor(seconds / 60)
    return f"{minutes} min {seconds - 60 * minutes:.0f} s"
