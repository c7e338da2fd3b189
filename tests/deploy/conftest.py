"""Fixtures of the deployment tests: the Dockerfile read into stages, so that the static
check and the runtime-venv test both work from the file itself rather than from a copy of
what it says.

Test modules are imported with --import-mode=importlib and cannot import this file, so
the parsed file travels as fixtures.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path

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
    base: str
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


def parse_dockerfile(text: str) -> list[Stage]:
    """Stages of a Dockerfile: continuation lines joined, comments and parser directives
    dropped, instructions before the first FROM (global ARGs) ignored."""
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
            stages.append(Stage(words[0], name))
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
