"""The whole real-data path in one test, each step the command a user runs: a folder
dataset of labelled photos -> ``python -m model.train`` (a few steps of a tiny model) ->
``python -m model.evaluate`` -> ``python -m export`` (which reads the run folder only) -> a
real ``python -m service`` process answering ``/grasp`` on one of the photos."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import httpx

from model.data.folder import FolderDataset
from model.data.synthetic.copy import main as copy_main

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).parent / "service" / "live.py")
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

ROOT = Path(__file__).parents[1]
TINY = [
    "model.input_size=64", "model.width=8", "model.dim=32", "model.heads=2", "model.fusion_layers=1",
    "model.condition_dim=32", "model.hidden=64", "model.local_grid=3", "batch_size=8", "warmup_steps=2",
    "log_every=2", "data_workers=1", "tune_steps=2,3", "N=50", "eval_every_minutes=1000", "bf16=false", "max_steps=4",
]


def _run(*args: str) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def test_a_folder_dataset_trains_evaluates_exports_and_serves(tmp_path):
    photos = tmp_path / "photos"
    copy_main(["--layout", "folder", "--out", str(photos), "--train", "60", "--val", "0", "--test", "8", "--workers", "1"])
    shutil.rmtree(photos / "splits")  # a user's folder: the lines' "split" fields and the hash rule decide
    data = ["--set", "data.source=folder", "--set", f"data.root={photos}"]
    run = tmp_path / "run"
    train_args = [a for kv in TINY + [f"run_dir={run}", f"cache_dir={tmp_path / 'cache'}"] for a in ("--set", kv)]
    log = _run("-m", "model.train", *data, *train_args).stderr
    assert "data: folder (photos, train=official)" in log
    assert (run / "export-samples" / "calibration" / "labels.jsonl").exists()

    out = tmp_path / "eval.json"
    _run("-m", "model.evaluate", "--checkpoint", str(run / "model.pt"), "--json", str(out))  # the run's own source
    result = json.loads(out.read_text())
    rows = {(r["sampler"], r["steps"]): r for r in result["rows"]}
    n_test = sum(s.present for s in FolderDataset(photos, "test"))
    assert {r["split"] for r in result["rows"]} == {"test"} and rows[("consistency", 3)]["n"] == n_test
    assert {(r["sampler"], r["steps"]) for r in result["summary"]} >= {("consistency", 3)} and "H" not in result["summary"][0]

    bundle = tmp_path / "bundle"
    shutil.rmtree(tmp_path / "cache")  # the export needs the run folder, not the data
    shutil.move(photos, tmp_path / "photos-gone")
    _run("-m", "export", "--checkpoint", str(run / "model.pt"), "--evaluation", str(out), "--out", str(bundle),
         "--parity-samples", "8")
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["name"] == "llgd-folder" and manifest["training"]["data"].startswith("folder")

    image = next((tmp_path / "photos-gone" / "images").iterdir()).read_bytes()
    server = live.start(bundle, tmp_path)
    try:
        answer = httpx.post(f"{server.url}/grasp", files={"image": ("photo.jpg", image, "image/jpeg")},
                            data={"prompt": "grasp the red mug by its handle", "seed": "1"}, timeout=60)
    finally:
        live.stop(server)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["model"]["name"] == "llgd-folder" and body["image"] == {"width": 416, "height": 416}
    assert body["grasps"] and all(0 <= g["x"] <= 416 and 0 <= g["y"] <= 416 for g in body["grasps"])


GA_TRAIN = '.venv/bin/python -m model.train --set data.source=grasp-anything++ --set data.root=IMAGES --set data.annotations_root=ANNOTATIONS --set run_dir=runs/ga'
GA_EVALUATE = '.venv/bin/python -m model.evaluate --checkpoint runs/ga/model.pt --set data.source=grasp-anything++ --set data.root=IMAGES --set data.annotations_root=ANNOTATIONS --json eval.json'


def _official_keys(split: str, count: int) -> list[str]:
    text = (ROOT / "model" / "data" / "splits" / "grasp-anything++" / f"{split}.txt").read_text()
    return text.split()[:count]


def write_grasp_anything_pp(images: Path, annotations: Path) -> None:
    """A tiny Grasp-Anything++ as downloaded, under real keys of the official split lists:
    synthetic scenes as the pictures, two parts an object."""
    import pickle

    import cv2
    import torch

    from model.data.synthetic import SyntheticDataset
    from model.data.synthetic.copy import at_release_size

    for folder in (images / "image", annotations / "grasp_label_positive", annotations / "grasp_instructions"):
        folder.mkdir(parents=True)
    keys = _official_keys("train_seen", 6) + _official_keys("test_seen", 2) + _official_keys("test_unseen", 2)
    scenes = (at_release_size(s) for s in SyntheticDataset("train", 100, seed=3) if s.present)
    for key in keys:
        sha = key.rsplit("_", 1)[0]
        for part in ("body", "handle"):
            s = next(scenes)
            cv2.imwrite(str(images / "image" / f"{sha}.jpg"), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
            rows = [[1.0, g.x, g.y, g.width, g.height, -g.angle] for g in s.grasps]
            torch.save(torch.tensor(rows), annotations / "grasp_label_positive" / f"{key}_{part}.pt")
            (annotations / "grasp_instructions" / f"{key}_{part}.pkl").write_bytes(pickle.dumps(s.prompt))


def test_the_readme_s_grasp_anything_commands(tmp_path):
    images, annotations = tmp_path / "grasp-anything", tmp_path / "grasp-anything++"
    write_grasp_anything_pp(images, annotations)

    def run(command: str, *extra: str) -> str:
        args = command.replace("IMAGES", str(images)).replace("ANNOTATIONS", str(annotations)).split()[1:]
        done = subprocess.run([sys.executable, *args, *extra], cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
        return done.stderr

    tiny = [a for kv in TINY + [f"cache_dir={tmp_path / 'cache'}"] for a in ("--set", kv)]
    log = run(GA_TRAIN, *tiny)
    assert "validation: " in log and (tmp_path / "runs" / "ga" / "export-samples").exists()
    run(GA_EVALUATE)
    result = json.loads((tmp_path / "eval.json").read_text())
    assert {r["split"] for r in result["rows"]} == {"test_seen", "test_unseen"}
    assert {r["n"] for r in result["rows"] if r["sampler"] == "consistency"} == {4}  # 2 keys x 2 parts
    assert {r["part"] for r in result["by_part"]} == {"body", "handle"} and not result["presence"]
    assert "H" in result["summary"][0]
