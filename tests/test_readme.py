"""The README is the first thing a user reads, so none of its commands may rot.

Every command in its ```sh blocks, and every command written inline in its prose (a
`` `make bundle MODEL_DIR=...` `` span: see ``PROSE_COMMAND``), has an entry in
``EXERCISED``: a test in this file that runs it (in a shortened form where the real one
takes an hour: a tiny model for a few steps, fewer parity samples), an existing test
elsewhere that runs the same thing, CI (``.ci/run``), or "not run here" for docker and
kubectl, which the README must then say. A new README command without an entry fails
``test_every_readme_command_is_exercised``; an entry naming a test of this file that does
not use the command (its text, or the constant holding it, in the test or its fixtures)
fails ``test_each_test_named_uses_its_command``.

The README's tables are checked against their sources too: the configuration table against
``service.settings.Settings``, the make targets against ``make help``, the default model's
numbers against ``models/default/evaluation.json``, and the API example's JSON and the
real-photo measurement against what the served default bundle answers.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).parents[1]
README = (ROOT / "README.md").read_text()
NOT_RUN = "not run here"
CI = "ci: .ci/run runs it"
# Benchmarks print figures and take minutes; no test runs them, and the README says so.
BENCH = "a benchmark: never run by the tests"
# Run by hand where it can run (root, buildah; minutes): the README's comment says when.
IMAGE_TEST = "make image-test"
BY_HAND = "by hand: not in make test"
# The model of tests/model/test_train.py's TINY list: seconds per step instead of minutes.
TINY = [
    "model.input_size=64", "model.width=8", "model.dim=32", "model.heads=2", "model.fusion_layers=1",
    "model.condition_dim=32", "model.hidden=64", "model.local_grid=3", "train_samples=240", "val_samples=24",
    "batch_size=16", "warmup_steps=5", "log_every=2", "data_workers=1", "tune_steps=2,3", "N=50", "lr=3e-3",
    "eval_every_minutes=1000", "bf16=false", "max_steps=4",
]
# make, with the install step taken as done: the test runs inside the installed .venv, and
# a pip install in the middle of a test would be slow and touch the shared environment.
MAKE = ["make", "--no-print-directory", "-o", "install", "-o", ".venv/.installed"]  # no "Entering directory" lines under a parent make

SCENE = ".venv/bin/python -c \"import cv2; from model.data.synthetic import SyntheticDataset as D; s = D('test_unseen', 30)[12]; cv2.imwrite('scene.png', cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))\""
CURL = 'curl -F image=@scene.png -F prompt="grasp the purple ball please" -F num_grasps=3 -F seed=3 localhost:8000/grasp'
PHOTO = 'curl -F image=@.venv/lib/python3.11/site-packages/matplotlib/mpl-data/sample_data/grace_hopper.jpg -F prompt="pick up the hat" -F seed=7 localhost:8000/grasp'
CLIENT_INSTALL = "python3 -m venv client-env && client-env/bin/pip install './client[draw]'"
CLIENT_CLI = 'client-env/bin/llgd-client grasp scene.png "grasp the purple ball please" --num-grasps 3 --seed 3 --out annotated.png'
TRAIN_VIT = 'make model RUN_DIR=runs/vit TRAIN_ARGS="--set max_minutes=20 --set model.encoder=vit"'
EVALUATE_VIT = "make evaluate MODEL_DIR=runs/vit/refit"
BUNDLE_VIT = "make bundle MODEL_DIR=runs/vit/refit BUNDLE_DIR=bundles/mine"
MAKE_BUNDLE = "make bundle"
MAKE_SERVE = "make serve"
SERVE_MINE = "make serve BUNDLE_DIR=bundles/mine"
SERVE_FLOAT32 = "LLGD_PRECISION=float32 make serve"
REFIT = "python -m model.refit"
SHOW = ".venv/bin/python -m model.show --checkpoint models/default/model.pt --out predictions.png"

# README command -> how it is exercised: a test of this file, "path::test" elsewhere, CI, or
# not run here (the README line must say so).
EXERCISED = {
    MAKE_SERVE: "test_the_api_commands",
    "make test": CI,
    SCENE: "test_the_api_commands",
    CURL: "test_the_api_commands",
    PHOTO: "test_the_real_photo_measurement",
    CLIENT_INSTALL: "test_the_client_installs_alone_and_its_cli_runs",
    CLIENT_CLI: "test_the_client_installs_alone_and_its_cli_runs",
    "make model": "test_make_model_trains",
    TRAIN_VIT: "test_make_model_trains",
    ".venv/bin/torchrun --standalone --nproc_per_node 2 -m model.train --set run_dir=runs/ddp":
        "tests/model/test_train.py::test_ddp_with_two_cpu_processes",
    "make evaluate EVAL_JSON=eval.json": "tests/model/test_evaluate.py::test_evaluation_json",
    SHOW: "test_model_show_draws_the_default_model",
    MAKE_BUNDLE: "test_the_api_commands",  # the `bundle` fixture runs make bundle's recipe
    SERVE_MINE: "test_the_api_commands",  # the `service` fixture does exactly this
    SERVE_FLOAT32: "test_the_real_photo_measurement",  # the `service` fixture, float32 pinned
    EVALUATE_VIT: "test_make_model_trains",
    BUNDLE_VIT: "test_make_model_trains",
    REFIT: "test_make_model_trains",  # make model's second line
    "python -m bench": BENCH,
    IMAGE_TEST: BY_HAND,  # its fast parts are tests/deploy/test_build_stage.py and test_image_test.py
    "docker build -t llgd:0.1.0 . && docker run --rm -p 8000:8000 llgd:0.1.0": NOT_RUN,
    "docker compose up --build": NOT_RUN,
    "kubectl apply -f deploy/k8s/": NOT_RUN,
    # On Grasp-Anything: run as written (a tiny model) on a tiny Grasp-Anything++ under official keys
    ".venv/bin/python -m model.train --set data.source=grasp-anything++ --set data.root=IMAGES "
    "--set data.annotations_root=ANNOTATIONS --set run_dir=runs/ga": "tests/test_real_data_path.py::test_the_readme_s_grasp_anything_commands",
    ".venv/bin/python -m model.evaluate --checkpoint runs/ga/model.pt --set data.source=grasp-anything++ --set data.root=IMAGES "
    "--set data.annotations_root=ANNOTATIONS --json eval.json": "tests/test_real_data_path.py::test_the_readme_s_grasp_anything_commands",
}


# --- reading the README ---------------------------------------------------------------------


def split_comment(line: str) -> tuple[str, str]:
    """``cmd   # comment`` -> (cmd, comment); a ``#`` inside quotes is part of the command."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].strip(), line[i + 1:].strip()
    return line.strip(), ""


def readme_commands() -> list[tuple[str, str]]:
    """(command, comment) for every line of every ```sh block (``\\`` continuations joined)."""
    out = []
    for block in re.findall(r"^```sh\n(.*?)^```", README, re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            command, comment = split_comment(line)
            if command:
                out.append((command, comment))
    return out


# An inline code span of the prose that a reader would paste into a shell: a make target
# with variables, a python -m / .venv/bin/ / curl / docker / kubectl / pip / torchrun line,
# each optionally after NAME=value assignments. A bare `make bundle` names a target (the
# make targets table checks those), and is taken as a command only where EXERCISED has it.
PROSE_COMMAND = re.compile(r"(?:[A-Z][A-Z0-9_]*=\S+ )*(?:make [\w-]+ [A-Z_]+=\S+|(?:\.venv/bin/)?python3? -m \w|"
                           r"\.venv/bin/\S+ |curl |docker |kubectl |pip |torchrun )")


def readme_prose_commands() -> list[tuple[str, str]]:
    """(command, its paragraph) for the commands written inline outside the code blocks."""
    prose = re.sub(r"^```.*?^```", "", README, flags=re.S | re.M)
    out = []
    for paragraph in re.split(r"\n\s*\n", prose):
        for span in re.findall(r"`([^`]+)`", paragraph):
            span = " ".join(span.split())  # a span may wrap across lines
            if PROSE_COMMAND.match(span) or span in EXERCISED:
                out.append((span, paragraph))
    return out


def section(title: str) -> str:
    match = re.search(rf"^##+ {re.escape(title)}\n(.*?)(?=^## |\Z)", README, re.S | re.M)
    assert match, f"no section {title!r} in the README"
    return match.group(1)


def table_rows(text: str) -> list[list[str]]:
    """The body rows of the Markdown tables in ``text``, as lists of stripped cells."""
    rule = re.compile(r"^\|[\s\-|]+\|$")
    lines = text.splitlines() + [""]
    rows = []
    for line, after in zip(lines, lines[1:]):
        if line.startswith("|") and not rule.match(line) and not rule.match(after):  # not a rule, not a header
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


def ticked(cell: str) -> str | None:
    match = re.search(r"`([^`]*)`", cell)
    return match.group(1) if match else None


# --- the static checks ----------------------------------------------------------------------


def test_every_readme_command_is_exercised():
    commands = readme_commands()
    prose = readme_prose_commands()
    missing = [c for c, _ in commands + prose if c not in EXERCISED]
    assert not missing, f"README commands with no entry in EXERCISED (add a test or mark them): {missing}"
    stale = set(EXERCISED) - {c for c, _ in commands + prose}
    assert not stale, f"EXERCISED names commands the README no longer has: {sorted(stale)}"
    for command, paragraph in prose:
        if EXERCISED[command] == NOT_RUN:
            assert NOT_RUN in paragraph, f"the README's paragraph with {command!r} must say it is {NOT_RUN}"
    # a prose command's "comment" is its paragraph; one run by hand is marked where its block gives it
    for command, comment in commands + [(c, p) for c, p in prose if EXERCISED[c] != BY_HAND]:
        how = EXERCISED[command]
        if how == NOT_RUN:
            assert NOT_RUN in comment, f"the README must mark {command!r} as ({NOT_RUN})"
        elif how == BY_HAND:
            assert re.search(r"not\s+(in|part\s+of)\s+`?make\s+test", comment), f"the README must say {command!r} is not in make test"
            assert re.search(rf"^{re.escape(command.split()[1])}:", (ROOT / "Makefile").read_text(), re.M)
        elif how == BENCH:
            assert "never run by the tests" in section("Benchmarks"), "the README must say the benchmarks are never run by the tests"
        elif how == CI:
            last = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line.strip()][-1]
            assert last.strip() == command, f".ci/run ends with {last!r}, not {command!r}"
        elif "::" in how:
            path, name = how.split("::")
            assert re.search(rf"^def {name}\(", (ROOT / path).read_text(), re.M), f"{how} does not exist"
        else:
            assert callable(globals().get(how)) and how.startswith("test_"), f"no test {how} in this file"


def _functions_here() -> dict[str, ast.FunctionDef]:
    tree = ast.parse(Path(__file__).read_text())
    return {node.name: node for node in tree.body if isinstance(node, ast.FunctionDef)}


def _uses(name: str, functions: dict[str, ast.FunctionDef], seen: set[str] | None = None) -> str:
    """The source of test or fixture ``name`` and of the fixtures of this file it takes."""
    seen = set() if seen is None else seen
    if name in seen or name not in functions:
        return ""
    seen.add(name)
    node = functions[name]
    text = ast.get_source_segment(Path(__file__).read_text(), node) or ""
    return text + "".join(_uses(a.arg, functions, seen) for a in node.args.args)


def test_each_test_named_uses_its_command():
    """An entry must name a test that runs the command: the command's text, or the name of
    the constant that holds it, appears in the test or in a fixture of this file it takes."""
    functions = _functions_here()
    constants = {value: name for name, value in globals().items() if name.isupper() and isinstance(value, str)}
    unused = []
    for command, how in EXERCISED.items():
        if how in (NOT_RUN, CI, BENCH, BY_HAND) or "::" in how:
            continue
        source = _uses(how, functions)
        # the source minus EXERCISED itself: naming the command there is no use of it
        if command not in source.replace("in EXERCISED", "") and not (
                command in constants and re.search(rf"\b{constants[command]}\b", source)):
            unused.append((command, how))
    assert not unused, f"tests that EXERCISED names but that do not use the command: {unused}"


def test_the_configuration_table_lists_every_setting_with_its_default():
    from service.settings import ENV_PREFIX, Settings

    rows = {ticked(r[0]): r[1] for r in table_rows(section("Configuration")) if ticked(r[0])}
    declared = {ENV_PREFIX + name.upper(): field.default for name, field in Settings.model_fields.items()}
    assert set(rows) == set(declared), (sorted(set(declared) - set(rows)), sorted(set(rows) - set(declared)))
    for variable, default in declared.items():
        cell = rows[variable]
        if default is None:
            assert cell == "unset", (variable, cell)
        elif isinstance(default, (int, float)):
            assert float(ticked(cell)) == default, (variable, cell, default)
        else:
            assert ticked(cell) == str(default), (variable, cell, default)


def make_help_targets() -> set[str]:
    out = subprocess.run(["make", "-s", "help"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         check=True).stdout
    return {line.split()[1] for line in out.splitlines() if line.startswith("make ")}


def test_the_make_targets_table_matches_make_help():
    listed = [ticked(r[0]) for r in table_rows(section("Make targets"))]
    assert all(t and t.startswith("make ") for t in listed), listed
    targets = [t.split()[1] for t in listed]
    assert len(targets) == len(set(targets)), targets
    helped = make_help_targets()
    assert set(targets) == helped, (sorted(helped - set(targets)), sorted(set(targets) - helped))


def percent(value: float) -> str:
    return f"{100 * value:.1f} %"


def test_the_default_models_numbers_are_those_of_its_evaluation():
    evaluation = json.loads((ROOT / "models" / "default" / "evaluation.json").read_text())
    text = section("What the default model can and cannot do")
    summary = {(r["sampler"], r["steps"]): r for r in evaluation["summary"]}
    rows = [r for r in table_rows(text) if r[0] in ("consistency", "ode (the teacher)")]
    assert len(rows) == 4, rows
    for sampler, steps, seen, unseen in rows:
        row = summary[(sampler.split()[0], int(steps.split()[0]))]
        assert (seen, unseen) == (percent(row["seen"]), percent(row["unseen"])), (sampler, steps, row)
    n = {r["split"]: r["n"] for r in evaluation["rows"] if r["sampler"] == "consistency" and r["steps"] == 3}
    assert f"{n['test_seen']} / {n['test_unseen']} scenes" in text
    presence = {r["split"]: r for r in evaluation["presence"]}
    assert (f"{percent(presence['test_seen']['accuracy'])} correct on `test_seen` and "
            f"{percent(presence['test_unseen']['accuracy'])} on\n  `test_unseen`") in text
    kinds = {r["kind"]: r["success"] for r in evaluation["by_kind"] if r["split"] == "test_unseen"}
    for word, kind in (("templates", "template"), ("combinations", "combination"), ("synonyms", "synonym")):
        assert f"held-out {word} {percent(kinds[kind])}" in " ".join(text.split()), kind
    regression = summary[("regression", None)]
    assert f"{percent(regression['seen'])} / {percent(regression['unseen'])}" in text, regression
    parts = {r["part"]: r["success"] for r in evaluation["by_part"] if r["split"] == "test_unseen"}
    weakest = min(parts, key=parts.get)
    assert weakest == "cap" and f"cap ({percent(parts['cap'])})" in text, (weakest, parts)


# --- the commands, run ----------------------------------------------------------------------


def run_shell(command: str, cwd: Path, timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("LLGD_")} | env
    proc = subprocess.run(["bash", "-c", command], cwd=cwd, env=environ, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{command}\nexit {proc.returncode}\n{proc.stderr[-3000:]}"
    return proc


def in_checkout(command: str) -> str:
    """A README command meant for the checkout's root, runnable from any folder."""
    return command.replace(".venv/", f"{ROOT}/.venv/")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def client_env_job(tmp_path_factory):
    """The README's client install, started before the slow export so that the two overlap.

    Shortened: without the ``draw`` extra (numpy and OpenCV are most of a minute's
    download); from a copy of client/, so that pip's build folders stay out of the checkout."""
    work = tmp_path_factory.mktemp("client")
    shutil.copytree(ROOT / "client", work / "client", ignore=shutil.ignore_patterns("build", "*.egg-info"))
    command = CLIENT_INSTALL.replace("'./client[draw]'", "./client")
    log = open(work / "install.log", "w")
    proc = subprocess.Popen(["bash", "-c", command], cwd=work, stdout=log, stderr=subprocess.STDOUT)
    yield work, proc
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    log.close()


@pytest.fixture(scope="module")
def bundle(client_env_job, tmp_path_factory) -> Path:
    """`make bundle`'s own recipe (read with make -n) into a temporary folder, with fewer
    parity and int8 samples (the graphs do not depend on them)."""
    out = tmp_path_factory.mktemp("bundle") / "mine"
    run_shell(make_recipe(MAKE_BUNDLE, f"BUNDLE_DIR={out}") + " --parity-samples 8 --int8-samples 8", ROOT, timeout=600)
    assert (out / "manifest.json").is_file()
    return out


def make_recipe(command: str, *variables: str) -> str:
    """The one line a README ``make TARGET VAR=...`` runs (make -n), with ``variables`` last
    (they win over the README's)."""
    words = shlex.split(command)
    assert words[0] == "make", command
    out = subprocess.run([*MAKE, "-n", *words[1:], *variables], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, check=True).stdout
    recipe = [" ".join(line.split()) for line in out.replace("\\\n", " ").strip().splitlines()]  # continuations joined
    assert len(recipe) == 1, recipe
    return recipe[0]


@pytest.fixture(scope="module")
def service(bundle):
    """`make serve BUNDLE_DIR=...` as the README gives it, on a free port; the whole process
    group is stopped afterwards (make, and the service under it)."""
    # The README's serve lines: MAKE_SERVE, SERVE_MINE, and SERVE_FLOAT32 (what this serves).
    variable, make, target = shlex.split(SERVE_FLOAT32)
    assert make == "make" and shlex.split(MAKE_SERVE)[1] == shlex.split(SERVE_MINE)[1] == target
    assert variable == "LLGD_PRECISION=float32", SERVE_FLOAT32
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("LLGD_")} | {"LLGD_PORT": str(port)}
    # float32 pinned: the README's answers are the float32 graphs', and `auto` would serve
    # int8 on a CPU with VNNI or AMX (int8 answers differ: another angle on the ball).
    env["LLGD_PRECISION"] = "float32"
    # -o on the manifest: the bundle is fresh, and a model retrained meanwhile must not re-export it here.
    argv = [*MAKE, "-o", f"{bundle}/manifest.json", target, f"BUNDLE_DIR={bundle}"]
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    try:
        while True:
            assert proc.poll() is None, "make serve exited"
            try:
                if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "make serve was not ready in 180 s"
            time.sleep(0.3)
        yield port
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    """A folder with the README's scene.png, written by the README's own command."""
    work = tmp_path_factory.mktemp("scene")
    run_shell(in_checkout(SCENE), work, timeout=120, PYTHONPATH=str(ROOT))
    assert (work / "scene.png").stat().st_size > 1000
    return work


def on_port(command: str, port: int) -> str:
    assert "localhost:8000" in command
    return command.replace("localhost:8000", f"127.0.0.1:{port}")


def readme_json() -> dict:
    blocks = re.findall(r"^```json\n(.*?)^```", section("The API"), re.S | re.M)
    assert len(blocks) == 1
    return json.loads(blocks[0])


@pytest.mark.slow
def test_the_api_commands(bundle, service, scene_dir):
    answer = json.loads(run_shell(on_port(CURL, service), scene_dir).stdout)
    shown = readme_json()
    assert set(answer) == set(shown) and set(answer["grasps"][0]) == set(shown["grasps"][0])
    assert set(answer["timing_ms"]) == set(shown["timing_ms"])
    for key in ("found", "image", "prompt", "truncated", "steps", "sampler", "seed"):
        assert answer[key] == shown[key], key
    assert answer["model"] == shown["model"]  # float32, pinned by the `service` fixture
    assert len(answer["grasps"]) == 3  # the README shows one of them
    # The README's numbers are the default model's real answer from its float32 bundle: same
    # seed, same grasps, up to how the float32 kernels round on this CPU.
    assert answer["presence"] == pytest.approx(shown["presence"], abs=0.01)
    best, printed = answer["grasps"][0], shown["grasps"][0]
    for key, tolerance in (("x", 1.0), ("y", 1.0), ("width", 1.0), ("height", 1.0), ("angle", 1.0), ("score", 0.01)):
        assert best[key] == pytest.approx(printed[key], abs=tolerance), (key, best[key], printed[key])


@pytest.mark.slow
def test_the_real_photo_measurement(service):
    """On `make bundle`'s bundle in float32, served by SERVE_FLOAT32 (the `service` fixture)."""
    answer = json.loads(run_shell(on_port(in_checkout(PHOTO), service), ROOT).stdout)
    prompt = re.search(r'prompt="([^"]+)"', PHOTO).group(1)
    row = next(r for r in table_rows(section("What the default model can and cannot do")) if r[1] == prompt)
    assert answer["found"] == (row[3] == "yes"), (row, answer)
    assert answer["presence"] == pytest.approx(float(row[2]), abs=0.01), (row, answer)
    assert answer["image"] == {"width": 512, "height": 600}
    if answer["found"]:
        x, y = (float(v) for v in re.search(r"\((\d+), (\d+)\)", row[4]).groups())
        best = answer["grasps"][0]
        # 10 px apart between CPUs (the README's note): far from the hat, ~400 px above, either way
        assert (best["x"], best["y"]) == (pytest.approx(x, abs=15), pytest.approx(y, abs=15)), (row, best)


@pytest.mark.slow
def test_the_client_installs_alone_and_its_cli_runs(client_env_job, service, scene_dir, tmp_path):
    work, install = client_env_job
    assert install.wait(300) == 0, (work / "install.log").read_text()[-3000:]
    url = f"http://127.0.0.1:{service}"
    # From its own venv, without the draw extra: the table, no picture.
    alone = CLIENT_CLI.replace("client-env/", f"{work}/client-env/").replace(" --out annotated.png", "")
    table = run_shell(alone, scene_dir, LLGD_URL=url).stdout
    assert table.startswith("found: yes") and "seed 3" in table, table
    # --out there needs the draw extra, and the CLI says to install it as the README does
    picture = subprocess.run(["bash", "-c", alone + " --out annotated.png"], cwd=scene_dir, capture_output=True,
                             text=True, timeout=120, env=os.environ | {"LLGD_URL": url})
    assert picture.returncode == 2 and "pip install './client[draw]'" in picture.stderr, picture.stderr
    assert "'./client[draw]'" in CLIENT_INSTALL
    # The whole line, picture included, with the project's venv (which has the draw extra).
    shutil.copy(scene_dir / "scene.png", tmp_path / "scene.png")
    full = CLIENT_CLI.replace("client-env/", f"{ROOT}/.venv/")
    out = run_shell(full, tmp_path, LLGD_URL=url).stdout
    assert "wrote annotated.png" in out and (tmp_path / "annotated.png").stat().st_size > 10_000


@pytest.mark.slow
def test_make_model_trains(tmp_path):
    """`make model RUN_DIR=... TRAIN_ARGS=...` as the README gives it, with a tiny model for
    4 steps appended and a 4-step refit (the same recipe trains the default model)."""
    words = shlex.split(TRAIN_VIT)
    assert words[:2] == ["make", "model"] and "make model" in EXERCISED
    args = dict(w.split("=", 1) for w in words[2:])
    run = tmp_path / "run"
    tiny = " ".join(f"--set {item}" for item in TINY + [f"cache_dir={tmp_path / 'cache'}"])
    refit = "--set max_steps=4 --set batch_size=8 --set log_every=2 --set eval_every_steps=1000"
    argv = [*MAKE, "model", f"RUN_DIR={run}", f"TRAIN_ARGS={args['TRAIN_ARGS']} {tiny}", f"REFIT_ARGS={refit}"]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["encoder"] == "vit" and config["max_minutes"] == 20 and config["run_dir"] == str(run)
    steps = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()
             if json.loads(line)["kind"] == "train"]
    assert steps[-1] == 4
    assert (run / "model.pt").stat().st_size > 0
    # stage 2: the heads refit on the frozen encoder, into RUN_DIR/refit (what the default model is)
    from model.train import read_record

    refit_record = read_record(run / "refit" / "model.pt")
    assert refit_record["refit"]["steps"] == 4 and refit_record["refit"]["checkpoint"] == str(run / "model.pt")
    assert sum(f"-m {REFIT.split()[-1]} " in line for line in make_lines("model")) == 1

    # Then the README's evaluate and bundle of that run's finished model, its refit (fewer
    # samples: the recipe is what is tested), with runs/vit standing for this run.
    local = lambda command: command.replace("runs/vit", str(run)).replace("bundles/mine", str(tmp_path / "mine"))
    evaluation = run / "refit" / "evaluation.json"
    assert make_recipe(local(EVALUATE_VIT)).count(f"{run}/refit/model.pt") == 1
    run_shell(make_recipe(local(EVALUATE_VIT)) + " --samples 32", ROOT, timeout=600)  # both splits hold absent targets by 32
    assert json.loads(evaluation.read_text())["summary"]
    run_shell(make_recipe(local(BUNDLE_VIT)) + " --parity-samples 4 --int8-samples 8", ROOT, timeout=600)
    manifest = json.loads((tmp_path / "mine" / "manifest.json").read_text())
    assert manifest["training"]["refit_steps"] == 4 and manifest["evaluation"]["summary"]


def make_lines(target: str) -> list[str]:
    return subprocess.run([*MAKE, "-n", target], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          check=True).stdout.splitlines()


def test_make_bundle_without_an_evaluation_says_what_to_run_first(tmp_path):
    (tmp_path / "model.pt").write_bytes(b"")  # never read: make stops before the export
    proc = subprocess.run([*MAKE, "bundle", f"MODEL_DIR={tmp_path}", f"BUNDLE_DIR={tmp_path / 'b'}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    first = proc.stderr.strip().splitlines()[0]
    assert first == (f"make bundle: {tmp_path}/evaluation.json is missing: run 'make evaluate MODEL_DIR={tmp_path}' "
                     "first (it writes it)"), proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "b").exists()


@pytest.mark.slow
def test_model_show_draws_the_default_model(tmp_path):
    command = in_checkout(SHOW).replace(" models/default/", f" {ROOT}/models/default/")
    run_shell(command, tmp_path, timeout=300, PYTHONPATH=str(ROOT))
    import cv2

    picture = cv2.imread(str(tmp_path / "predictions.png"))
    assert picture is not None and picture.shape[0] > 200 and picture.shape[1] > 200
