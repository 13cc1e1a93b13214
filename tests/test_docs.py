"""Every code block of README.md and docs/*.md runs as written, and every path and name the pages
give exists.

How a block runs: in fresh subprocesses whose working folder is a temporary one in which
``configs`` links to the repository's (so relative paths work and nothing is written into the
repository), with one torch thread. A ``python`` block is saved as a script and run with this
interpreter, as a user would (``workers > 1`` spawns processes that import that script). The
commands of a shell block (fenced ``bash`` blocks, the README's indented ones) run in order in
one folder, each matched by the first rule of ``_rule`` below that fits it; a command no rule
fits fails the test, so a new kind of command needs a rule here:

* installs (``pip``, ``venv``), the test suite itself, servers and the site build are skipped,
  with the reason; CI runs the README's install-and-test command and ``mkdocs build --strict``;
* a study (``python -m experiments configs/X.yaml ...``) is checked, not run: its command line
  parses with the runner's own parser and its config with the overrides loads and validates; each
  study runs end to end in its own test on ``configs/X_smoke.yaml``, which must exist. Smoke
  configs, ``--list``, ``--help`` and ``--report-only`` (on a copy of the committed records) run;
* benchmarks, rl-zoo3 and the visualiser run with the options of ``_BUDGET`` appended: argparse
  keeps the last value of an option, so they shrink the written run to seconds.

Budget override for training: ``sitecustomize.py`` (from a temporary folder put first on
``PYTHONPATH``, so spawned workers get it too) wraps SB3's ``OnPolicyAlgorithm.learn`` when
``stable_baselines3.common.on_policy_algorithm`` is imported: ``total_timesteps`` becomes at most
``DOCS_TEST_ITERATIONS`` (2) policy iterations, ``2 * n_steps * n_envs``. PPO, TRPO and their
``-Inq`` subclasses all train through it. Likewise ``rl.search.ProjectionPS`` takes at most
``DOCS_TEST_SEARCH_STEPS`` (10) optimizer steps per update instead of its default 100.
"""

from __future__ import annotations

import importlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ITERATIONS = 2
SEARCH_STEPS = 10
TIMEOUT_S = 600

_SITECUSTOMIZE = '''
"""Caps the training budgets of the docs' examples (see tests/test_docs.py)."""
import importlib.abc
import os
import sys


def _cap_learn(module):
    cls = module.OnPolicyAlgorithm
    learn, iterations = cls.learn, int(os.environ["DOCS_TEST_ITERATIONS"])

    def capped(self, total_timesteps, *args, **kwargs):
        per_iteration = self.n_steps * self.env.num_envs
        return learn(self, min(int(total_timesteps), iterations * per_iteration), *args, **kwargs)

    cls.learn = capped


def _cap_search_steps(module):
    cls = module.ProjectionPS
    init, steps = cls.__init__, int(os.environ["DOCS_TEST_SEARCH_STEPS"])

    def capped(self, *args, **kwargs):
        kwargs["steps"] = min(kwargs.get("steps", steps), steps)
        init(self, *args, **kwargs)

    cls.__init__ = capped


_PATCHES = {
    "stable_baselines3.common.on_policy_algorithm": _cap_learn,
    "rl.search.projection_ps": _cap_search_steps,
}


class _PatchOnImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in _PATCHES:
            return None
        for finder in sys.meta_path:
            spec = None if finder is self else finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        exec_module, patch = spec.loader.exec_module, _PATCHES[name]

        def exec_and_patch(module):
            exec_module(module)
            patch(module)

        spec.loader.exec_module = exec_and_patch
        return spec


if os.environ.get("DOCS_TEST_ITERATIONS"):
    sys.meta_path.insert(0, _PatchOnImport())
'''

# options appended to a command to make it cheap (the last value of an option wins)
_BUDGET = {
    "experiments.benchmarks.layers": ["--dims", "2", "--cases", "entropy-diag"],
    "experiments.benchmarks.sb3": [
        *("--steps", "256", "--reps", "1", "--envs", "CartPole-v1", "--pairs", "PPO"),
    ],
    "experiments.benchmarks.search_cost": [
        *("--dims", "2", "--iterations", "1", "--repeats", "1", "--eval-repeats", "1"),
    ],
    "experiments.tools.visualize": ["--mode", "plot"],  # no video: rendering one takes ~10 s
    "rl_zoo3.train": ["-n", "256"],
}
_SLOW_MODULES = {"experiments.benchmarks.sb3", "experiments.tools.visualize", "rl_zoo3.train"}


@dataclass(frozen=True)
class Block:
    page: Path
    line: int
    lang: str  # "python" or "shell"
    code: str

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT).as_posix()}:{self.line}"


def _fenced(text: str):
    for m in re.finditer(r"^```(\w*)[^\n]*\n(.*?)^```", text, flags=re.M | re.S):
        yield text.count("\n", 0, m.start()) + 1, m.group(1), m.group(2)


def _indented(text: str):
    """Indented code blocks (the README's commands) outside fences: lines indented by 4 spaces
    after a blank line."""
    unfenced = re.sub(
        r"^```.*?^```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.M | re.S
    )
    for m in re.finditer(r"(?:\A|\n\n)((?: {4}.*\n)+)", unfenced):
        yield unfenced.count("\n", 0, m.start(1)) + 1, textwrap.dedent(m.group(1))


def _blocks() -> list[Block]:
    blocks = []
    for page in PAGES:
        text = page.read_text()
        for line, lang, code in _fenced(text):
            if lang == "python":
                blocks.append(Block(page, line, "python", code))
            elif lang in ("bash", "sh", "shell", "console"):
                blocks.append(Block(page, line, "shell", code))
            else:
                assert lang == "text", f"{page.name}:{line}: label the fence (python/bash/text)"
        for line, code in _indented(text):
            blocks.append(Block(page, line, "shell", code))
    return blocks


BLOCKS = _blocks()


def _commands(code: str) -> list[list[str]]:
    """Shell commands: comments dropped, ``\\`` continuations joined, ``&&`` chains split."""
    commands = []
    for line in code.replace("\\\n", " ").splitlines():
        tokens = shlex.split(line, comments=True)
        while tokens:
            cut = tokens.index("&&") if "&&" in tokens else len(tokens)
            commands.append(tokens[:cut])
            tokens = tokens[cut + 1 :]
    return [c for c in commands if c]


def _module(cmd: list[str]) -> str | None:
    return cmd[2] if cmd[:2] in (["python", "-m"], ["python3", "-m"]) else None


def _rule(cmd: list[str]) -> tuple[str, str]:
    """(action, reason) for one command: action is skip, check, run or budget."""
    joined = " ".join(cmd)
    module = _module(cmd)
    if cmd[0] == "pip" or module in ("venv", "pip") or cmd[0] in (".", "source"):
        return "skip", "sets up the environment: CI runs the README's install-and-test command"
    if module == "pytest":
        return "skip", "the test suite itself"
    if cmd[0] == "mkdocs":
        return "skip", "the site: CI runs mkdocs build --strict (serve is a server)"
    if re.search(r"<\w+>|\[--", joined):
        return "skip", "a synopsis with placeholders, not a command"
    if module == "experiments":
        if {"--list", "--help"} & set(cmd) or "--report-only" in cmd:
            return "run", "cheap"
        config = next((t for t in cmd[3:] if t.endswith(".yaml")), "")
        if Path(config).stem.endswith("_smoke"):
            return "run", "a smoke config: seconds"
        return "check", "a study: command line and config checked, the study runs in its test"
    if module in _BUDGET:
        return "budget", f"run with {' '.join(_BUDGET[module])} appended"
    raise AssertionError(f"no rule for the command {joined!r}: add one to tests/test_docs.py")


def _is_slow(block: Block) -> bool:
    """Blocks that train, spawn workers or run more than a command line's parse: seconds each."""
    if block.lang == "python":
        return ".learn(" in block.code or "workers=" in block.code
    for cmd in _commands(block.code):
        action, _ = _rule(cmd)
        if action == "budget" and _module(cmd) in _SLOW_MODULES:
            return True
        if action == "run" and not {"--list", "--help"} & set(cmd):
            return True
    return False


@pytest.fixture(scope="module")
def site_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    site = tmp_path_factory.mktemp("docs_site")
    (site / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    return site


def _env(site_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    path = os.pathsep.join([str(site_dir), str(ROOT), env.get("PYTHONPATH", "")])
    env.update(
        PYTHONPATH=path.rstrip(os.pathsep),
        DOCS_TEST_ITERATIONS=str(ITERATIONS),
        DOCS_TEST_SEARCH_STEPS=str(SEARCH_STEPS),
        OMP_NUM_THREADS="1",
        MPLBACKEND="Agg",
    )
    return env


def _workdir(tmp_path: Path) -> Path:
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    return tmp_path


def _run(argv: list[str], cwd: Path, env: dict[str, str], what: str) -> None:
    out = subprocess.run(
        argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S, check=False
    )
    assert out.returncode == 0, (
        f"{what} exited {out.returncode}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    )


def _check_study(cmd: list[str]) -> None:
    from experiments.__main__ import build_parser
    from experiments.runner import load_experiment

    args = build_parser().parse_intermixed_args(cmd[3:])
    config = ROOT / args.config
    assert config.is_file(), args.config
    experiment = load_experiment(config, args.overrides)  # ConfigError names a bad key
    smoke = ROOT / "configs" / f"{experiment.name}_smoke.yaml"
    assert smoke.is_file(), f"{args.config}: no {smoke.relative_to(ROOT)} for its test"


# commands that need nothing from the ones before them and already ran in this session
_STANDALONE_DONE: set[tuple[str, ...]] = set()


def _run_shell(block: Block, cwd: Path, env: dict[str, str]) -> list[str]:
    skipped = []
    for cmd in _commands(block.code):
        action, reason = _rule(cmd)
        what = f"{block.id}: {' '.join(cmd)}"
        if action == "skip":
            skipped.append(f"{' '.join(cmd)} ({reason})")
            continue
        if action == "check":
            _check_study(cmd)
            continue
        standalone = "--report-only" in cmd or _module(cmd) in _BUDGET and "visualize" not in cmd[2]
        if standalone and tuple(cmd) in _STANDALONE_DONE:
            continue  # the same command on another page passed already
        if "--report-only" in cmd:
            config = next(t for t in cmd if t.endswith(".yaml"))
            records = ROOT / "results" / Path(config).stem
            if records.is_dir():
                shutil.copytree(records, cwd / "results" / records.name, dirs_exist_ok=True)
        argv = [sys.executable, *cmd[1:]] if cmd[0].startswith("python") else cmd
        if action == "budget":
            argv += _BUDGET[_module(cmd)]
        _run(argv, cwd, env, what)
        if standalone:
            _STANDALONE_DONE.add(tuple(cmd))
    return skipped


@pytest.mark.parametrize(
    "block",
    [pytest.param(b, marks=[pytest.mark.slow] if _is_slow(b) else [], id=b.id) for b in BLOCKS],
)
def test_code_block_runs_as_written(block: Block, tmp_path: Path, site_dir: Path) -> None:
    cwd, env = _workdir(tmp_path), _env(site_dir)
    if block.lang == "python":
        script = cwd / "block.py"
        script.write_text(block.code)
        _run([sys.executable, str(script)], cwd, env, block.id)
        return
    skipped = _run_shell(block, cwd, env)
    if skipped and len(skipped) == len(_commands(block.code)):
        pytest.skip("; ".join(skipped))


def test_every_command_has_a_rule() -> None:
    for block in BLOCKS:
        if block.lang == "shell":
            for cmd in _commands(block.code):
                _rule(cmd)


def test_training_blocks_run_under_the_budget_caps(tmp_path: Path, site_dir: Path) -> None:
    """The caps really shorten training: a 100,000-step learn stops after two iterations, and
    ProjectionPS takes 10 steps per update."""
    script = tmp_path / "cap.py"
    script.write_text(
        "import torch, rl\n"
        "from rl.search import ProjectionPS\n"
        "model = rl.PPOInq('MlpPolicy', 'CartPole-v1', n_steps=64, batch_size=64, n_epochs=1)\n"
        "model.learn(100_000)\n"
        "algo = ProjectionPS(torch.zeros(2), torch.eye(2), steps=50)\n"
        "print(algo.steps, model.num_timesteps)\n"
    )
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=_env(site_dir),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=True,
    )
    assert out.stdout.split()[-2:] == [str(SEARCH_STEPS), str(ITERATIONS * 64)]


# ---- paths and names the pages give


def _inline_code(text: str) -> list[str]:
    unfenced = re.sub(r"^```.*?^```", "", text, flags=re.M | re.S)
    return re.findall(r"`([^`\n]+)`", unfenced)


_PATH = re.compile(
    r"(?<![\w./<-])((?:configs|experiments|results|docs|tests|rl|projection_layers|\.ci)/"
    r"[^\s`'\")\]:;,]*)"
)


def _named_paths(text: str) -> set[str]:
    spans = _inline_code(text)
    spans += re.findall(r"\]\(([^)#\s]+)", text)  # Markdown links
    spans += re.findall(r'src="([^"]+)"', text)  # images
    spans += [code for _, lang, code in _fenced(text) if lang != "python"]
    spans += [code for _, code in _indented(text)]
    paths = set()
    for span in spans:
        paths.update(p.rstrip(".") for p in _PATH.findall(span))
    return paths


def _produced_by_a_shown_command(path: str) -> bool:
    """``results/<stem>/...`` of a config that a page runs is written by that command."""
    m = re.match(r"results/([\w-]+)(/|$)", path)
    if m is None:
        return False
    stem = m.group(1)
    return any(
        f"configs/{stem}.yaml" in " ".join(cmd)
        for b in BLOCKS
        if b.lang == "shell"
        for cmd in _commands(b.code)
        if _module(cmd) == "experiments"
    )


def _exists(path: str) -> bool:
    path = path.split("<", 1)[0]  # a placeholder: what comes before it exists
    if "*" in path:
        return any(ROOT.glob(path))
    return (ROOT / path).exists()


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_path_the_page_names_exists(page: Path) -> None:
    text = page.read_text()
    named = _named_paths(text)
    if page.name == "README.md":
        assert named, "the README names configs and docs pages"
    missing = [p for p in sorted(named) if not _exists(p)]
    missing = [p for p in missing if not _produced_by_a_shown_command(p)]
    assert not missing, f"{page.name} names paths that do not exist: {missing}"
    for name in re.findall(r"(?<![\w/*])([\w-]+\.ya?ml)$", "\n".join(_inline_code(text)), re.M):
        if "/" not in name:  # a config named by file name alone (the experiments table)
            assert any((ROOT / "configs").rglob(name)), f"{page.name}: configs/**/{name}"


def _resolve(dotted: str) -> object:
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError as e:
            if e.name is not None and not dotted.startswith(e.name):
                raise  # a dependency the module needs is missing: not the docs' fault
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_python_name_the_page_gives_exists(page: Path) -> None:
    """Dotted names (``rl.policies.ProjectedActorCriticPolicy``) and ``from X import Y`` in
    inline code resolve."""
    names = set()
    for span in _inline_code(page.read_text()):
        m = re.fullmatch(r"from ([\w.]+) import ([\w, ]+)", span.strip())
        if m:
            names.update(f"{m.group(1)}.{n.strip()}" for n in m.group(2).split(","))
        names.update(
            re.findall(r"(?<![\w.])((?:projection_layers|rl|experiments)(?:\.\w+)+)", span)
        )
    for name in sorted(names):
        try:
            _resolve(name)
        except (ImportError, AttributeError) as e:
            pytest.fail(f"{page.name}: `{name}` does not resolve ({e})")


# ---- the built site


@pytest.fixture(scope="module")
def built_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    site = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", PYTHONPATH=str(ROOT))
    _run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)], ROOT, env, "mkdocs"
    )
    return site


def _text_outside_math_and_code(html: str) -> str:
    """The text of the page's article (the navigation's copies of headings are typeset by
    javascripts/katex.js), without code and without the math arithmatex wrapped."""
    html = "".join(re.findall(r"<article\b.*?</article>", html, flags=re.S))
    html = re.sub(r"<(code|pre|script|style)\b.*?</\1>", " ", html, flags=re.S)
    html = re.sub(r'<(span|div) class="arithmatex">.*?</\1>', " ", html, flags=re.S)
    return re.sub(r"<[^>]+>", " ", html)


@pytest.mark.slow
def test_site_renders_math_offline_and_leaves_no_raw_tex(built_site: Path) -> None:
    """The math renderer ships with the site, and every formula of the pages and docstrings
    reaches it (arithmatex wraps it); a formula Markdown did not recognise stays raw TeX."""
    pages, raw = sorted(built_site.rglob("*.html")), []
    assert pages
    for page in pages:
        html = page.read_text()
        remote = re.findall(r'<(?:script|link)\b[^>]*(?:src|href)="(https?://[^"]+)"', html)
        assert not remote, f"{page.relative_to(built_site)} loads {remote}"
        for local in re.findall(r'<script src="([^"]+)"', html):
            local = local.split("?")[0]
            where = built_site / local.lstrip("/") if local.startswith("/") else page.parent / local
            assert where.resolve().is_file(), f"{page.relative_to(built_site)}: {local}"
        found = re.findall(r"\$\$|\$[^$\s][^$]*\$|\\\(|\\\[", _text_outside_math_and_code(html))
        raw += [f"{page.relative_to(built_site)}: {' '.join(t.split())[:80]}" for t in found]
    assert not raw, "raw TeX:\n" + "\n".join(raw)
    assert (built_site / "vendor" / "katex" / "katex.min.js").is_file()
    assert not (built_site / "hooks").exists(), "the build's hooks are not pages"
    reference = (built_site / "reference" / "projection_layers" / "index.html").read_text()
    assert "_BoundMixin" not in reference and "<blockquote>" not in reference
