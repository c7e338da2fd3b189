"""A user's mistake is one line: every command a user runs (model.train, model.trainset,
model.refit, model.finetune, model.evaluate, model.data.synthetic.copy), run for real as a
subprocess with a missing folder or file, a bad config key or value, a dataset that is not in
its layout, a stale pack or an unusable tower, exits 2 with ``error: ...`` naming the thing
on one line of stderr and no traceback, before any training. A bug of ours keeps its
traceback (model/cli.py decides by type)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # the tests are not a package
from tower_fixtures import IMAGE, write_tiny_clip  # noqa: E402

from core.grasp import Grasp  # noqa: E402
from model import cli, trainset  # noqa: E402
from model.config import TrainConfig, apply_overrides  # noqa: E402
from model.data.folder import write_folder  # noqa: E402
from model.data.sample import Sample  # noqa: E402

REPO = Path(__file__).parents[2]
DEFAULT_WEIGHTS = REPO / "models" / "default" / "model.pt"


STALE_KEYS = ["data.source=folder", "data.root={photos}", "cache_dir={tmp}/cache-stale", "data_workers=1",
              "model.input_size=64"]
# name: (the command line after ``python -m``, what its one line must name), with the paths
# the fixture makes ({tmp}, {nowhere}, {clip}, ...) filled in
CASES = {
    "train: a text tower folder that is not there": (
        ["model.train", "--set", "model.text_encoder=clip:{nowhere}"], ["{nowhere}", "no such folder"]),
    "train: an unknown key": (["model.train", "--set", "model.dimm=8"], ["model.dimm", "the keys are", "model.dim"]),
    "train: a value of the wrong type": (["model.train", "--set", "model.dim=wide"], ["model.dim", "an integer", "wide"]),
    "train: a data.root that is not there": (
        ["model.train", "--set", "data.source=folder", "--set", "data.root={nowhere}"], ["data.root", "{nowhere}"]),
    "train: a --config file that is not JSON": (["model.train", "--config", "{tmp}/bad.json"],
                                               ["{tmp}/bad.json", "not valid JSON", "line 1"]),
    "train: an input size the tower does not take": (
        ["model.train", "--set", "model.encoder=clip:{clip}", "--set", "model.input_size=64",
         "--set", "cache_dir={tmp}/cache-tower", "--set", "run_dir={tmp}/run-tower"],
        ["model.input_size=64", "clip:{clip}", f"resolution is {IMAGE['image_size']}"]),
    "trainset: a malformed label line": (
        ["model.trainset", "--set", "data.source=folder", "--set", "data.root={bad_labels}",
         "--set", "cache_dir={tmp}/cache-bad"], ["{bad_labels}/labels.jsonl", "line 13", "not valid JSON"]),
    "trainset: a stale pack": (["model.trainset", *[a for kv in STALE_KEYS for a in ("--set", kv)]],
                               ["{stale}", "stale", "remove it and pack again"]),
    "trainset: an image encoder of no kind": (["model.trainset", "--set", "model.encoder=resnet"],
                                              ["model.encoder=resnet", "unknown tower"]),
    "evaluate: a checkpoint that is not there": (
        ["model.evaluate", "--checkpoint", "{tmp}/none.pt", "--json", "{tmp}/eval.json"],
        ["--checkpoint {tmp}/none.pt", "model.train"]),
    "evaluate: a required option left out": (["model.evaluate", "--checkpoint", "{default}"], ["--json"]),
    "evaluate: a data.root that is not there": (
        ["model.evaluate", "--checkpoint", "{default}", "--json", "{tmp}/eval.json",
         "--set", "data.source=folder", "--set", "data.root={nowhere}"], ["data.root", "{nowhere}"]),
    "refit: a checkpoint that is not there": (["model.refit", "--set", "checkpoint={tmp}/none.pt"],
                                             ["checkpoint={tmp}/none.pt"]),
    "finetune: a start that is not there": (["model.finetune", "--start", "{tmp}/none.pt"], ["--start {tmp}/none.pt"]),
    "finetune: no data to fine-tune on": (["model.finetune", "--start", "{default}"],
                                          ["give the data to fine-tune on", "data.source=folder"]),
    "copy: an --out that exists": (["model.data.synthetic.copy", "--layout", "folder", "--out", "{tmp}"],
                                   ["--out {tmp}", "exists"]),
}


def _photos(root: Path) -> Path:
    samples = [Sample(np.full((40, 40, 3), 10 * k, np.uint8), f"grasp thing {k}", [Grasp(20, 20, 10, 4, 9.0 * k)])
               for k in range(12)]
    return write_folder(root, samples, image_format="png", split_of=lambda s: "train")


def _paths(tmp: Path) -> dict[str, str]:
    """The folders and files the cases name, made: a tiny CLIP folder, a labels.jsonl with a
    typo in its last line, a config file that is not JSON, a stale pack."""
    paths = {"tmp": str(tmp), "nowhere": str(tmp / "nowhere"), "default": str(DEFAULT_WEIGHTS),
             "clip": str(write_tiny_clip(tmp / "clip")), "bad_labels": str(_photos(tmp / "bad-labels")),
             "photos": str(_photos(tmp / "photos"))}
    with open(tmp / "bad-labels" / "labels.jsonl", "a") as f:
        f.write('{"image": "nothing.png", "prompt": \n')  # the 13th line, cut short
    (tmp / "bad.json").write_text('{"lr": 0.001,,}')
    # a pack under the name the folder's training set has, from another identity (an older format)
    keys = [kv.format(**paths) for kv in STALE_KEYS]
    stale = tmp / "cache-stale" / trainset.training_source(apply_overrides(TrainConfig(), keys))[0]
    stale.mkdir(parents=True)
    (stale / trainset.INDEX).write_text(json.dumps({"identity": {"format": "llgd-shards/0"}, "shards": []}))
    return paths | {"stale": str(stale)}


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def ran(tmp) -> dict[str, tuple[subprocess.CompletedProcess, list[str]]]:
    """Every case's command, run for real (a few at a time: each starts its own interpreter)."""
    paths = _paths(tmp)
    env = os.environ | {"HF_HUB_OFFLINE": "1"}
    env.pop(cli.TRACEBACK_ENV, None)

    def run(argv):
        return subprocess.run([sys.executable, "-m", *[a.format(**paths) for a in argv]], cwd=REPO, capture_output=True,
                              text=True, timeout=300, env=env)

    with ThreadPoolExecutor(3) as pool:
        done = dict(zip(CASES, pool.map(run, [argv for argv, _ in CASES.values()])))
    return {name: (done[name], [n.format(**paths) for n in names]) for name, (_, names) in CASES.items()}


# the mistakes found while the dataset is read, after the command's log of what it reads
# (its "data: ..." line, the text encoder loading); every other one is all the command prints
FOUND_READING = ("trainset: a malformed label line", "trainset: a stale pack")


@pytest.mark.parametrize("case", list(CASES))
def test_a_users_mistake_is_one_line_naming_it_and_exit_2(ran, case):
    proc, names = ran[case]
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == cli.USAGE_ERROR, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], proc.stderr[-3000:]
    assert len(lines) == 1 or case in FOUND_READING, proc.stderr[-3000:]
    assert all(n in errors[0] for n in names), (errors[0], names)


def test_a_wrong_input_size_is_refused_before_any_packing(ran, tmp):
    """The refusal comes at the start, so nothing was packed (its cache_dir is not even made)."""
    assert ran["train: an input size the tower does not take"][0].returncode == cli.USAGE_ERROR
    assert not (tmp / "cache-tower").exists() and not (tmp / "run-tower").exists()


def test_a_bug_keeps_its_traceback():
    """A plain ValueError, KeyError or OSError of another kind is ours: run() does not hide it."""
    def bug(exc):
        def main():
            raise exc
        return main

    for exc in (ValueError("invalid literal for int()"), KeyError("shards"), OSError(28, "No space left on device")):
        with pytest.raises(type(exc)):
            cli.run(bug(exc))


def test_run_prints_a_users_mistake_on_one_line(capsys, monkeypatch, tmp_path):
    def main():
        raise cli.ConfigError("data.root: /photos is not a folder\n  (it was given as photos)")

    with pytest.raises(SystemExit) as exit_:
        cli.run(main)
    assert exit_.value.code == 2
    assert capsys.readouterr().err == "error: data.root: /photos is not a folder; (it was given as photos)\n"

    def missing():
        open(tmp_path / "labels.jsonl")

    with pytest.raises(SystemExit):
        cli.run(missing)
    assert capsys.readouterr().err == f"error: {tmp_path / 'labels.jsonl'}: No such file or directory\n"

    class BundleError(Exception):  # a command's own type (export's), given to run()
        pass

    def export():
        raise BundleError("bundle/manifest.json: sha256 of encoder.onnx does not match")

    with pytest.raises(SystemExit):
        cli.run(export, BundleError)
    assert capsys.readouterr().err.startswith("error: bundle/manifest.json")
    monkeypatch.setenv(cli.TRACEBACK_ENV, "1")  # the traceback, where one asks for it
    with pytest.raises(cli.ConfigError):
        cli.run(main)


def test_config_errors_are_still_value_errors():
    """Code that caught a config's ValueError catches its ConfigError."""
    assert issubclass(cli.ConfigError, ValueError)
    with pytest.raises(ValueError, match="unknown config key 'model.dimm'"):
        apply_overrides(TrainConfig(), ["model.dimm=8"])
    with pytest.raises(cli.ConfigError, match="unknown config keys: model.dimm"):
        TrainConfig.from_dict({"model": {"dimm": 8}})
