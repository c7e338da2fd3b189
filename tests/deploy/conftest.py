"""Fixtures of the deployment tests: the Dockerfile read into stages, so that the static
check and the runtime-venv test both work from the file itself rather than from a copy of
what it says.

Test modules are imported with --import-mode=importlib and cannot import this file, so
the parsed file travels as fixtures.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shlex
import shutil
import site
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import pytest

ROOT = Path(__file__).parents[2]
DOCKERFILE = ROOT / "Dockerfile"


@dataclass
class Instruction:
    keyword: str  # upper case: FROM, RUN, COPY, ...
    args: str  # the rest of the instruction, continuation lines joined
    line: int

    def exec_form(self) -> list[str] | None:
        """The JSON array of an exec-form CMD / ENTRYPOINT / HEALTHCHECK CMD, else None."""
        text = self.args
        if self.keyword == "HEALTHCHECK":
            words = text.split()
            while words and words[0].startswith("--"):
                words.pop(0)
            if not words or words[0].upper() != "CMD":
                return None
            text = text[text.upper().index("CMD", text.index(words[0])) + 3:]
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            return None
        return value if isinstance(value, list) and all(isinstance(v, str) for v in value) else None

    def flags(self) -> dict[str, str]:
        """Leading ``--name=value`` flags (COPY --from=..., HEALTHCHECK --interval=...)."""
        out = {}
        for word in self.args.split():
            if not word.startswith("--"):
                break
            name, _, value = word[2:].partition("=")
            out[name] = value
        return out

    def words(self) -> list[str]:
        """The arguments after the flags, shell-split."""
        return [w for w in shlex.split(self.args) if not w.startswith("--")]


@dataclass
class Stage:
    base: str  # with the global ARG defaults substituted: what `docker build` uses unless told otherwise
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]

    def last(self, keyword: str) -> Instruction | None:
        found = self.all(keyword)
        return found[-1] if found else None

    def env(self) -> dict[str, str]:
        """ENV of this stage, in order (``ENV A=1 B=2`` form)."""
        out: dict[str, str] = {}
        for inst in self.all("ENV"):
            for word in shlex.split(inst.args):
                name, eq, value = word.partition("=")
                assert eq, f"Dockerfile line {inst.line}: write ENV as NAME=value"
                out[name] = value
        return out

    def args(self) -> dict[str, str | None]:
        """ARG of this stage: name -> default (None for an ARG without one)."""
        out: dict[str, str | None] = {}
        for inst in self.all("ARG"):
            name, eq, value = inst.args.strip().partition("=")
            out[name] = value if eq else None
        return out

    def copied(self) -> list[str]:
        """The build-context paths this stage COPYs (not those from another stage)."""
        return [word for c in self.all("COPY") if "from" not in c.flags() for word in c.words()[:-1]]

    def workdir(self) -> str:
        inst = self.last("WORKDIR")
        return inst.args.strip() if inst else "/"

    def pip_installs(self) -> list[list[str]]:
        """Every ``pip install ...`` command in the stage's RUNs, as argument lists after
        ``install`` (a RUN may chain several commands with ``&&``)."""
        found = []
        for inst in self.all("RUN"):
            for command in inst.args.split("&&"):
                words = shlex.split(command)
                if words[:2] == ["pip", "install"] or words[:4] == ["python", "-m", "pip", "install"]:
                    found.append(words[words.index("install") + 1:])
        return found


def global_args(text: str) -> dict[str, str]:
    """The ARGs before the first FROM, with their defaults (those a FROM line may use)."""
    out = {}
    for raw in text.splitlines():
        line = raw.strip()
        if line.upper().startswith("FROM "):
            break
        if line.upper().startswith("ARG "):
            name, _, value = line[4:].strip().partition("=")
            out[name] = value
    return out


def parse_dockerfile(text: str) -> list[Stage]:
    """Stages of a Dockerfile: continuation lines joined, comments and parser directives
    dropped, global ARGs (before the first FROM) substituted into the FROM lines."""
    defaults = global_args(text)
    stages: list[Stage] = []
    pending, start = "", 0
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if line.startswith("#") or (not line and not pending):
            continue  # Docker drops comment lines even inside a continued instruction
        if not pending:
            start = number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        whole = (pending + line).strip()
        pending = ""
        keyword, _, args = whole.partition(" ")
        inst = Instruction(keyword.upper(), args.strip(), start)
        if inst.keyword == "FROM":
            words = [w for w in args.split() if not w.startswith("--platform")]
            name = words[2] if len(words) >= 3 and words[1].upper() == "AS" else None
            base = re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: defaults[m.group(1) or m.group(2)], words[0])
            stages.append(Stage(base, name))
        elif stages:
            stages[-1].instructions.append(inst)
    assert not pending, "the Dockerfile ends inside a continued line"
    return stages


@pytest.fixture(scope="session")
def stages() -> list[Stage]:
    return parse_dockerfile(DOCKERFILE.read_text())


@pytest.fixture(scope="session")
def runtime_stage(stages) -> Stage:
    """The final stage: what the image runs."""
    return stages[-1]


@pytest.fixture(scope="session")
def build_stage(stages, runtime_stage) -> Stage:
    """The stage the runtime copies its bundle from."""
    (copy,) = [c for c in runtime_stage.all("COPY") if "from" in c.flags()]
    return next(s for s in stages if s.name == copy.flags()["from"])


@contextmanager
def built_once_in(tmp_path_factory, name: str) -> Iterator[tuple[Path, bool]]:
    """(folder, build?) for a folder that all xdist workers of this run share: the first
    builds it, the others wait for it and use it, so a venv or an export is made once per
    run rather than once per worker."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    path, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        build = not done.exists()
        if build and path.exists():
            shutil.rmtree(path)  # half built by a worker whose build failed
        yield path, build
        done.touch()  # not reached when the build failed: the next worker tries again


def copy_context_into(stage: Stage, into: Path) -> None:
    """What ``stage`` COPYs from the build context, and nothing else, placed as it places it
    (relative targets under its WORKDIR, which ``into`` stands for)."""
    for copy in stage.all("COPY"):
        if "from" in copy.flags():
            continue
        *sources, target = copy.words()
        for source in sources:
            src = ROOT / source
            if src.is_dir():  # Docker copies a folder's contents into the target
                shutil.copytree(src, into / target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
                                dirs_exist_ok=True)
            else:  # a file: into a target ending in /, else as the target
                dst = into / target / src.name if target.endswith("/") else into / target
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dst)


# Run a module with this interpreter's packages but nothing of the checkout: -S skips the
# site hooks, and with them the editable install's finder, which would find a package the
# tree lacks in the checkout (as the export found service/ while the image's build lacked it).
_ISOLATED = ("import runpy, sys; sys.path[1:1] = {paths!r}; sys.argv[0] = {module!r}; "
             "runpy.run_module({module!r}, run_name='__main__', alter_sys=True)")


def run_isolated(argv: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    """``python -m module args...`` (argv as a Dockerfile RUN writes it) in ``cwd``, where
    only ``cwd`` and the installed third-party packages are importable."""
    assert argv[:2] == ["python", "-m"], argv
    module, args = argv[2], argv[3:]
    paths = [p for p in site.getsitepackages() if Path(p).is_dir()]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    return subprocess.run([sys.executable, "-S", "-c", _ISOLATED.format(paths=paths, module=module), *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def export_command(build_stage: Stage) -> list[str]:
    """The build stage's ``python -m export ...`` RUN, as words."""
    (export,) = [r.args for r in build_stage.all("RUN") if "-m export" in r.args]
    return shlex.split(export)


@pytest.fixture(scope="session")
def build_tree(tmp_path_factory, build_stage) -> Path:
    """The build stage's WORKDIR: exactly what it COPYs from the context."""
    with built_once_in(tmp_path_factory, "build-stage-tree") as (path, build):
        if build:
            path.mkdir(parents=True)
            copy_context_into(build_stage, path)
    return path


@pytest.fixture(scope="session")
def isolated():
    """``run_isolated`` for the test modules, which cannot import this file."""
    return run_isolated


@pytest.fixture(scope="session")
def export_argv(build_stage) -> list[str]:
    return export_command(build_stage)


@pytest.fixture(scope="session")
def built_once():
    """``built_once_in(name)`` bound to this run's temporary folders."""
    return built_once_in


@pytest.fixture(scope="session")
def copy_context():
    return copy_context_into
