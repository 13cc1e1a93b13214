"""The experiment runner: a YAML config in, runs on local processes or a Ray cluster, one
record per finished run on disk (so an interrupted experiment resumes), TensorBoard logs and the
experiment's report out.

An experiment is a module (listed in [`EXPERIMENTS`][experiments.registry.EXPERIMENTS]) that defines

- ``Config``: a dataclass of typed fields with defaults (see [`config`][experiments.runner.config]);
- ``runs(cfg) -> list[Run]``: the independent units of work, each with an id and a seed;
- ``run(cfg, run, writer) -> dict``: does one run; ``writer`` is a TensorBoard ``SummaryWriter``
  for that run (or ``None``); returns a JSON-serialisable dict;
- ``report(cfg, results, outdir)``: writes figures and tables from ``{run.id: result}``;
- optionally ``RESULT_KEYS``: the keys every result of ``run`` has. A stored record whose result
  lacks one is treated as corrupt (a warning, and the run is done again), and a ``run`` that
  returns a result without one fails.

Runs execute on a `LocalBackend` (this process or a process pool) or on a Ray cluster with
`RayBackend` (``from experiments.runner import RayBackend``; needs the ``ray`` extra). See
`run_experiment()` for the output layout, resume and changed configs.
"""

from experiments.runner.config import ConfigError
from experiments.runner.experiment import (
    ConfigChangedError,
    Experiment,
    ExperimentFailed,
    NoResultsError,
    NotAnExperimentError,
    OutDirBusyError,
    OutDirError,
    load_experiment,
    run_experiment,
)
from experiments.runner.ray import RayBackend
from experiments.runner.tasks import (
    Backend,
    LocalBackend,
    Run,
    RunOutcome,
    RunTask,
    execute_task,
    make_run_id,
    seed_everything,
)

__all__ = [
    "Backend",
    "ConfigChangedError",
    "ConfigError",
    "Experiment",
    "ExperimentFailed",
    "LocalBackend",
    "NoResultsError",
    "NotAnExperimentError",
    "OutDirBusyError",
    "OutDirError",
    "RayBackend",
    "Run",
    "RunOutcome",
    "RunTask",
    "execute_task",
    "load_experiment",
    "make_run_id",
    "run_experiment",
    "seed_everything",
]
